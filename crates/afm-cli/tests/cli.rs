//! End-to-end tests of the `afm` binary on tiny captures.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use serde_json::Value;

/// The tiny-size options every synth in these tests uses.
const TINY: &[&str] = &[
    "--points", "24x24", "--width", "48", "--height", "48", "--frames", "12", "--env-n", "16",
];

fn afm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_afm"))
        .args(args)
        .output()
        .expect("cannot start the afm binary")
}

fn ok(args: &[&str]) -> String {
    let out = afm(args);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "afm {args:?} failed:\nstdout:\n{stdout}\nstderr:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

fn fails(args: &[&str]) -> String {
    let out = afm(args);
    assert!(
        !out.status.success(),
        "afm {args:?} should have failed:\n{}",
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// One patchwork sphere capture shared by the tests, synthesised once per run under
/// Cargo's scratch folder for integration tests (so nothing is left in /tmp).
fn capture() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let cap = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-capture");
        let mut args = vec![
            "synth",
            "--out",
            s(&cap),
            "--force",
            "--material",
            "patchwork",
            "--cells",
            "2",
        ];
        args.extend_from_slice(TINY);
        let stdout = ok(&args);
        assert!(stdout.contains("seconds:"), "{stdout}");
        cap
    })
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn synth_writes_a_complete_capture_that_info_accepts() {
    let cap = capture();
    for f in [
        "capture.json",
        "mesh.obj",
        "frames/00000.exr",
        "frames/00011.exr",
        "masks/00011.png",
        "truth/result.json",
        "truth/diffuse_albedo.exr",
        "truth/lighting.exr",
        "truth/lighting_cube.exr",
        "truth/edges.exr",
    ] {
        assert!(cap.join(f).is_file(), "{f} missing");
    }
    let c = read_json(&cap.join("capture.json"));
    assert_eq!(c["format"], "afm-capture/1");
    assert_eq!(c["frames"].as_array().unwrap().len(), 12);
    assert_eq!(c["truth"]["result"], "truth/result.json");
    assert_eq!(c["truth"]["environment"]["procedural"], "studio");
    let mask = image::open(cap.join("masks/00003.png"))
        .unwrap()
        .into_luma8();
    assert_eq!(mask.dimensions(), (48, 48));
    assert!(mask.pixels().all(|p| p.0[0] == 0 || p.0[0] == 255));
    assert!(mask.pixels().any(|p| p.0[0] == 255));
    let lighting = afm_core::io::read_rgb_f32(&cap.join("truth/lighting.exr")).unwrap();
    assert_eq!(lighting.width, 2 * lighting.height);

    let info = ok(&["info", s(cap)]);
    assert!(info.contains("frames:    12"), "{info}");
    assert!(info.contains("pinhole 48x48"), "{info}");
    assert!(info.contains("no problems found"), "{info}");
    let info = ok(&["info", s(&cap.join("truth"))]);
    assert!(info.contains("UV atlas 24x24"), "{info}");
    assert!(info.contains("no problems found"), "{info}");
}

#[test]
fn info_reports_a_missing_frame() {
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    let mut args = vec!["synth", "--out", s(&cap), "--material", "homogeneous"];
    args.extend_from_slice(TINY);
    ok(&args);
    std::fs::remove_file(cap.join("frames/00005.exr")).unwrap();
    let out = afm(&["info", s(&cap)]);
    assert!(!out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("frame 5") && stdout.contains("00005.exr"),
        "{stdout}"
    );
}

/// A views file: the capture's camera, two of its poses rotated, the given file paths.
fn views_file(dir: &Path, paths: &[&str]) -> PathBuf {
    let mut c = read_json(&capture().join("capture.json"));
    let frames = c["frames"].as_array().unwrap().clone();
    c["frames"] = Value::Array(
        paths
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let mut f = frames[3 * i + 1].clone();
                f["file_path"] = Value::from(*p);
                f.as_object_mut().unwrap().remove("mask_path");
                f
            })
            .collect(),
    );
    let p = dir.join("views.json");
    std::fs::write(&p, serde_json::to_string_pretty(&c).unwrap()).unwrap();
    p
}

#[test]
fn relight_writes_exr_and_masks_with_zeros_outside() {
    let dir = tempfile::tempdir().unwrap();
    let views = views_file(dir.path(), &["img/a.exr", "b.exr"]);
    let out = dir.path().join("out");
    let truth = capture().join("truth");
    let stdout = ok(&[
        "relight",
        s(&truth),
        "--env",
        "sky",
        "--views",
        s(&views),
        "--out",
        s(&out),
        "--env-n",
        "16",
    ]);
    assert!(stdout.contains("2 views"), "{stdout}");
    for (img, mask) in [("img/a.exr", "img/a_mask.png"), ("b.exr", "b_mask.png")] {
        let rgb = afm_core::io::read_rgb_f32(&out.join(img)).unwrap();
        assert_eq!((rgb.width, rgb.height), (48, 48));
        let m = image::open(out.join(mask)).unwrap().into_luma8();
        assert_eq!(m.dimensions(), (48, 48));
        let mut inside = 0;
        for (px, mp) in rgb.data.iter().zip(m.pixels()) {
            match mp.0[0] {
                0 => assert_eq!(*px, [0.0; 3]),
                255 => {
                    inside += 1;
                }
                v => panic!("mask value {v}"),
            }
        }
        assert!(inside > 100, "{inside} object pixels");
        assert!(rgb.data.iter().any(|p| p[0] > 0.0));
    }
}

#[test]
fn relight_refuses_paths_climbing_out_of_the_output_folder() {
    let dir = tempfile::tempdir().unwrap();
    let views = views_file(dir.path(), &["ok.exr", "../escape.exr"]);
    let out = dir.path().join("out");
    let truth = capture().join("truth");
    let err = fails(&[
        "relight",
        s(&truth),
        "--env",
        "sky",
        "--views",
        s(&views),
        "--out",
        s(&out),
        "--env-n",
        "16",
    ]);
    assert!(
        err.contains("frames[1].file_path") && err.contains(".."),
        "{err}"
    );
    assert!(!dir.path().join("escape.exr").exists());
    assert!(
        !out.join("ok.exr").exists(),
        "nothing is rendered before the check"
    );
    let views = views_file(dir.path(), &["/tmp/abs.exr"]);
    let err = fails(&[
        "relight",
        s(&truth),
        "--env",
        "sky",
        "--views",
        s(&views),
        "--out",
        s(&out),
        "--env-n",
        "16",
    ]);
    assert!(err.contains("absolute"), "{err}");
}

fn eval(result: &Path, report: &Path) -> Value {
    let truth = capture().join("truth");
    let stdout = ok(&[
        "eval",
        s(result),
        "--truth",
        s(&truth),
        "--views",
        "3",
        "--env-n",
        "16",
        "--out",
        s(report),
    ]);
    assert!(stdout.contains("diffuse albedo"), "{stdout}");
    read_json(report)
}

#[test]
fn eval_of_the_truth_is_exact_and_of_an_altered_result_is_not() {
    let dir = tempfile::tempdir().unwrap();
    let truth = capture().join("truth");
    let r = eval(&truth, &dir.path().join("self.json"));
    let envs: Vec<&str> = r["relight"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["env"].as_str().unwrap())
        .collect();
    // The capture used studio, so the defaults are the other three.
    assert_eq!(envs, ["sky", "room", "step:4"]);
    for e in r["relight"].as_array().unwrap() {
        assert!(e["error"].as_f64().unwrap() < 1e-4, "{e}");
    }
    assert!(r["diffuse_albedo"]["error"].as_f64().unwrap() < 1e-4, "{r}");
    assert!(
        r["specular_albedo"]["error"].as_f64().unwrap() < 1e-4,
        "{r}"
    );
    assert!(r["ndf"].as_f64().unwrap() < 1e-4, "{r}");

    // Halve the diffuse albedo of every other valid point.
    let (_, mut file, mut maps) = afm_core::result::read_result(&truth).unwrap();
    let altered = dir.path().join("altered");
    std::fs::create_dir_all(&altered).unwrap();
    let mut k = 0;
    for t in 0..maps.len() {
        if maps.valid[t] {
            k += 1;
            if k % 2 == 0 {
                maps.diffuse_albedo[t] = maps.diffuse_albedo[t].map(|v| v * 0.5);
            }
        }
    }
    file.capture = std::fs::canonicalize(capture().join("capture.json"))
        .unwrap()
        .display()
        .to_string();
    for f in [&file.lighting, &file.lighting_cube, &file.edges] {
        std::fs::copy(truth.join(f), altered.join(f)).unwrap();
    }
    afm_core::result::write_result(&altered, &file, &maps).unwrap();
    let r = eval(&altered, &dir.path().join("altered.json"));
    let worst = r["relight"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["error"].as_f64().unwrap())
        .fold(0.0, f64::max);
    assert!(worst > 0.01, "{r}");
    assert!(r["diffuse_albedo"]["error"].as_f64().unwrap() > 0.1, "{r}");
    assert!(
        r["specular_albedo"]["error"].as_f64().unwrap() < 1e-4,
        "{r}"
    );
}

#[test]
fn missing_capture_json_fails_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nothing-here/capture.json");
    let err = fails(&["info", s(&missing)]);
    assert!(err.contains(s(&missing)), "{err}");
    let err = fails(&["info", s(dir.path())]);
    assert!(
        err.contains("neither capture.json nor result.json"),
        "{err}"
    );
    let views = dir.path().join("views.json");
    let err = fails(&[
        "relight",
        s(&capture().join("truth")),
        "--env",
        "sky",
        "--views",
        s(&views),
        "--out",
        s(dir.path()),
    ]);
    assert!(err.contains(s(&views)), "{err}");
}

#[test]
fn bad_synth_arguments_are_refused_with_a_reason() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c");
    let err = fails(&["synth", "--out", s(&out), "--spp", "2"]);
    assert!(err.contains("--spp 2 must be odd"), "{err}");
    let err = fails(&["synth", "--out", s(&out), "--material", "velvet"]);
    assert!(err.contains("velvet"), "{err}");
    let err = fails(&["synth", "--out", s(&out), "--env", "/no/such/env.exr"]);
    assert!(err.contains("/no/such/env.exr"), "{err}");
    let err = fails(&["synth", "--out", s(&out), "--env-n", "100"]);
    assert!(err.contains("power of two"), "{err}");
    let err = fails(&["synth", "--out", s(&out), "--backend", "tpu"]);
    assert!(err.contains("tpu"), "{err}");
}

#[test]
fn synth_of_a_mesh_without_uvs_uses_vertex_points() {
    let teapot =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/meshes/teapot.ply");
    if !teapot.exists() {
        eprintln!("skipping: {} not found", teapot.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    let mut args = vec![
        "synth",
        "--out",
        s(&cap),
        "--shape",
        s(&teapot),
        "--material",
        "diffuse-patchwork",
        "--env",
        "room",
        "--vertical",
        "--camera",
        "ortho",
    ];
    args.extend_from_slice(TINY);
    ok(&args);
    let info = ok(&["info", s(&cap.join("truth"))]);
    assert!(info.contains("vertices"), "{info}");
    let truth = cap.join("truth");
    let report = dir.path().join("r.json");
    ok(&[
        "eval",
        s(&truth),
        "--truth",
        s(&truth),
        "--views",
        "2",
        "--env-n",
        "16",
        "--env",
        "sky",
        "--out",
        s(&report),
    ]);
    let r = read_json(&report);
    assert!(r["relight"][0]["error"].as_f64().unwrap() < 1e-4, "{r}");
    // Diffuse only: no specular truth to score.
    assert!(r["ndf"].is_null(), "{r}");
}

#[test]
fn bench_quick_prints_the_table() {
    let stdout = ok(&["bench", "--quick"]);
    assert!(stdout.contains("point-frames/s"), "{stdout}");
    assert!(
        stdout.contains("cpu-brute") && stdout.contains("cpu "),
        "{stdout}"
    );
    assert!(stdout.contains("rayon threads"), "{stdout}");
}
