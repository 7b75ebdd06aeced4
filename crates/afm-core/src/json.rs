//! Private helpers for reading the JSON formats with errors that name the file and the full
//! key (`frames[3].object_to_world`), and for writing numbers and matrices the way the spec
//! shows them.

use std::path::Path;

use glam::Mat4;
use serde_json::{Map, Value};

use crate::{Error, Result};

/// Reads a JSON file into a `Value`; I/O and syntax errors name the file.
pub(crate) fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| Error::format(path, format!("invalid JSON: {e}")))
}

/// `parent.key`, or `key` at the top level.
pub(crate) fn key_path(parent: &str, key: &str) -> String {
    if parent.is_empty() {
        key.to_string()
    } else {
        format!("{parent}.{key}")
    }
}

/// Typed access to one JSON file, so every error carries the file's path.
pub(crate) struct Doc<'p> {
    pub path: &'p Path,
}

impl<'p> Doc<'p> {
    pub fn err(&self, what: impl Into<String>) -> Error {
        Error::format(self.path, what)
    }

    /// `v` as an object; `name` is its key path (empty for the top level).
    pub fn obj<'v>(&self, v: &'v Value, name: &str) -> Result<&'v Map<String, Value>> {
        v.as_object().ok_or_else(|| {
            if name.is_empty() {
                self.err("the top level must be a JSON object")
            } else {
                self.err(format!("\"{name}\" must be a JSON object"))
            }
        })
    }

    /// The required key `key` of the object at `parent`.
    pub fn req<'v>(&self, o: &'v Map<String, Value>, parent: &str, key: &str) -> Result<&'v Value> {
        match o.get(key) {
            Some(v) => Ok(v),
            None => Err(self.err(format!(
                "missing required key \"{}\"",
                key_path(parent, key)
            ))),
        }
    }

    /// An optional key; JSON `null` counts as absent.
    pub fn opt<'v>(&self, o: &'v Map<String, Value>, key: &str) -> Option<&'v Value> {
        o.get(key).filter(|v| !v.is_null())
    }

    pub fn as_str<'v>(&self, v: &'v Value, name: &str) -> Result<&'v str> {
        v.as_str()
            .ok_or_else(|| self.err(format!("\"{name}\" must be a string, found {v}")))
    }

    pub fn as_f64(&self, v: &Value, name: &str) -> Result<f64> {
        match v.as_f64() {
            Some(x) if x.is_finite() => Ok(x),
            _ => Err(self.err(format!("\"{name}\" must be a finite number, found {v}"))),
        }
    }

    pub fn as_positive(&self, v: &Value, name: &str) -> Result<f64> {
        let x = self.as_f64(v, name)?;
        if x > 0.0 {
            Ok(x)
        } else {
            Err(self.err(format!("\"{name}\" must be > 0, found {x}")))
        }
    }

    pub fn as_positive_u32(&self, v: &Value, name: &str) -> Result<u32> {
        match v.as_u64() {
            Some(n) if n > 0 && n <= u32::MAX as u64 => Ok(n as u32),
            _ => Err(self.err(format!("\"{name}\" must be a positive integer, found {v}"))),
        }
    }

    pub fn req_str<'v>(
        &self,
        o: &'v Map<String, Value>,
        parent: &str,
        key: &str,
    ) -> Result<&'v str> {
        self.as_str(self.req(o, parent, key)?, &key_path(parent, key))
    }

    /// A 4x4 row-major nested array (`p_world = M * p_local`) that must be a rigid transform:
    /// rotation orthonormal within 1e-3 with determinant +1, last row `0 0 0 1`.
    pub fn rigid_mat4(&self, v: &Value, name: &str) -> Result<Mat4> {
        let shape = || {
            self.err(format!(
                "\"{name}\" must be a 4x4 nested array of numbers (row-major), found {v}"
            ))
        };
        let rows = v.as_array().filter(|r| r.len() == 4).ok_or_else(shape)?;
        let mut m = [[0.0f64; 4]; 4];
        for (r, row) in rows.iter().enumerate() {
            let row = row.as_array().filter(|c| c.len() == 4).ok_or_else(shape)?;
            for (c, x) in row.iter().enumerate() {
                m[r][c] = x.as_f64().filter(|x| x.is_finite()).ok_or_else(shape)?;
            }
        }
        let last = m[3];
        if last[0].abs() > 1e-6
            || last[1].abs() > 1e-6
            || last[2].abs() > 1e-6
            || (last[3] - 1.0).abs() > 1e-6
        {
            return Err(self.err(format!(
                "\"{name}\" is not rigid: its last row is {last:?}, expected [0, 0, 0, 1]"
            )));
        }
        let mut worst = 0.0f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| m[k][i] * m[k][j]).sum();
                let target = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((dot - target).abs());
            }
        }
        if worst > 1e-3 {
            return Err(self.err(format!(
                "\"{name}\" is not rigid: its rotation part is not orthonormal (max |R^T R - I| = {worst:.3e} > 1e-3); scale and shear are not allowed"
            )));
        }
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        if (det - 1.0).abs() > 1e-3 {
            return Err(self.err(format!(
                "\"{name}\" is not rigid: its rotation has determinant {det:.4}, expected +1 (a reflection?)"
            )));
        }
        Ok(mat4_from_rows(&m))
    }
}

/// glam stores matrices by column; the files store them by row, so the nested arrays are
/// transposed on the way in and out.
pub(crate) fn mat4_from_rows(m: &[[f64; 4]; 4]) -> Mat4 {
    let f = |r: usize, c: usize| m[r][c] as f32;
    Mat4::from_cols_array_2d(&[
        [f(0, 0), f(1, 0), f(2, 0), f(3, 0)],
        [f(0, 1), f(1, 1), f(2, 1), f(3, 1)],
        [f(0, 2), f(1, 2), f(2, 2), f(3, 2)],
        [f(0, 3), f(1, 3), f(2, 3), f(3, 3)],
    ])
}

/// Rows of `m` for writing, numbers as [`short_f64`].
pub(crate) fn mat4_to_rows(m: &Mat4) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        let v = m.row(r).to_array();
        for c in 0..4 {
            row[c] = short_f64(v[c]);
        }
    }
    out
}

/// The `f64` with the shortest decimal form that still reads back as `x`: `0.3f32` is
/// written as `0.3`, not `0.30000001192092896`, so the files stay readable by people.
pub(crate) fn short_f64(x: f32) -> f64 {
    if x.is_finite() {
        x.to_string().parse().unwrap_or(x as f64)
    } else {
        x as f64
    }
}
