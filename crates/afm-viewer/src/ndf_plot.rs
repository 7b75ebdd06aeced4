//! The NDF plot: data preparation (pure, testable) and a small line plot drawn with egui's
//! painter.

use afm_core::result::NDF_SAMPLES;
use egui::{Align2, Color32, FontId, Pos2, Rect, Response, Sense, Stroke, StrokeKind, Ui, Vec2};

/// A tabulated NDF ready to plot: `D` against `theta_h` in degrees.
#[derive(Clone, Debug, PartialEq)]
pub struct NdfCurve {
    /// The 32 samples as `[theta_h_deg, D]`; sample `k` is at `k * lambda / 31`.
    /// Non-finite values are replaced by 0.
    pub points: Vec<[f32; 2]>,
    /// The support `lambda` in degrees (D is zero beyond it).
    pub lambda_deg: f32,
    /// The largest `D` (at least a tiny positive value, so the plot never divides by 0).
    pub d_max: f32,
}

/// Prepares the plot of one point's NDF from its 32 samples and its `lambda` in radians.
/// A non-finite or negative `lambda` counts as 0.
pub fn ndf_curve(samples: &[f32; NDF_SAMPLES], lambda_rad: f32) -> NdfCurve {
    let lambda_rad = if lambda_rad.is_finite() {
        lambda_rad.max(0.0)
    } else {
        0.0
    };
    let lambda_deg = lambda_rad.to_degrees();
    let step = lambda_deg / (NDF_SAMPLES - 1) as f32;
    let points: Vec<[f32; 2]> = samples
        .iter()
        .enumerate()
        .map(|(k, &d)| [k as f32 * step, if d.is_finite() { d } else { 0.0 }])
        .collect();
    let d_max = points.iter().map(|p| p[1]).fold(1e-12_f32, f32::max);
    NdfCurve {
        points,
        lambda_deg,
        d_max,
    }
}

impl NdfCurve {
    /// Right end of the plot's theta axis: a little beyond `lambda`, at least 1 degree,
    /// so the drop to zero beyond `lambda` shows.
    pub fn theta_max_deg(&self) -> f32 {
        (self.lambda_deg * 1.15).max(1.0)
    }

    /// The polyline in screen coordinates inside `rect`: the 32 samples, then zero from
    /// `lambda` to [`Self::theta_max_deg`]. `D = 0` is the bottom edge, `d_max` the top.
    pub fn to_screen(&self, rect: Rect) -> Vec<Pos2> {
        let tmax = self.theta_max_deg();
        let map = |[t, d]: [f32; 2]| {
            Pos2::new(
                rect.min.x + rect.width() * (t / tmax),
                rect.max.y - rect.height() * (d / self.d_max).clamp(0.0, 1.0),
            )
        };
        let mut pts: Vec<Pos2> = self.points.iter().map(|&p| map(p)).collect();
        pts.push(map([self.lambda_deg, 0.0]));
        pts.push(map([tmax, 0.0]));
        pts
    }
}

/// Draws `curve` as a line plot of the given size (axes, the curve, a marker at `lambda`,
/// axis annotations).
pub fn paint_ndf(ui: &mut Ui, curve: &NdfCurve, size: Vec2) -> Response {
    let (response, painter) = ui.allocate_painter(size, Sense::hover());
    let visuals = ui.visuals();
    let text_color = visuals.text_color();
    let frame = response.rect;
    painter.rect_filled(frame, 2.0, visuals.extreme_bg_color);
    let plot = Rect::from_min_max(
        frame.min + Vec2::new(36.0, 8.0),
        frame.max - Vec2::new(8.0, 20.0),
    );
    let axis = Stroke::new(1.0, visuals.weak_text_color());
    painter.rect_stroke(plot, 0.0, axis, StrokeKind::Middle);
    let tmax = curve.theta_max_deg();
    let x_lambda = plot.min.x + plot.width() * (curve.lambda_deg / tmax);
    painter.line_segment(
        [
            Pos2::new(x_lambda, plot.min.y),
            Pos2::new(x_lambda, plot.max.y),
        ],
        Stroke::new(1.0, Color32::from_rgb(200, 120, 40)),
    );
    painter.line(
        curve.to_screen(plot),
        Stroke::new(1.5, Color32::from_rgb(90, 170, 255)),
    );
    let font = FontId::proportional(11.0);
    painter.text(
        Pos2::new(plot.min.x, plot.max.y + 2.0),
        Align2::LEFT_TOP,
        "0",
        font.clone(),
        text_color,
    );
    painter.text(
        Pos2::new(plot.max.x, plot.max.y + 2.0),
        Align2::RIGHT_TOP,
        format!("theta_h {tmax:.1} deg"),
        font.clone(),
        text_color,
    );
    painter.text(
        Pos2::new(plot.min.x - 3.0, plot.min.y),
        Align2::RIGHT_TOP,
        format!("{:.3}", curve.d_max),
        font.clone(),
        text_color,
    );
    painter.text(
        Pos2::new(plot.min.x - 3.0, plot.max.y),
        Align2::RIGHT_BOTTOM,
        "0",
        font,
        text_color,
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn curve_has_32_samples_up_to_lambda_and_a_zero_tail() {
        let samples: [f32; NDF_SAMPLES] = std::array::from_fn(|k| (31 - k) as f32);
        let c = ndf_curve(&samples, 31f32.to_radians());
        assert_eq!(c.points.len(), 32);
        assert!((c.lambda_deg - 31.0).abs() < 1e-4);
        for (k, p) in c.points.iter().enumerate() {
            assert!((p[0] - k as f32).abs() < 1e-3, "{p:?}");
            assert_eq!(p[1], (31 - k) as f32);
        }
        assert_eq!(c.d_max, 31.0);
        let rect = Rect::from_min_size(Pos2::new(10.0, 20.0), Vec2::new(100.0, 50.0));
        let s = c.to_screen(rect);
        assert_eq!(s.len(), 34);
        // D max at theta 0: top-left corner.
        assert!((s[0] - rect.left_top()).length() < 1e-4);
        // The tail lies on the bottom edge and ends at the right edge.
        assert!((s[33] - rect.right_bottom()).length() < 1e-4);
        assert!((s[32].y - rect.max.y).abs() < 1e-4);
        assert!(s.iter().all(|p| rect.expand(1e-3).contains(*p)));
    }

    #[test]
    fn curve_survives_bad_values() {
        let mut samples = [0.0; NDF_SAMPLES];
        samples[3] = f32::NAN;
        samples[4] = f32::INFINITY;
        let c = ndf_curve(&samples, f32::NAN);
        assert_eq!(c.lambda_deg, 0.0);
        assert!(c.points.iter().all(|p| p[0] == 0.0 && p[1] == 0.0));
        assert!(c.d_max > 0.0);
        assert_eq!(c.theta_max_deg(), 1.0);
        let rect = Rect::from_min_size(Pos2::ZERO, Vec2::splat(10.0));
        assert!(c
            .to_screen(rect)
            .iter()
            .all(|p| p.x.is_finite() && p.y.is_finite()));
    }
}
