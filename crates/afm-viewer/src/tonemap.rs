//! Tone mapping of linear radiance for display: exposure in stops, clamp, sRGB encode.

use afm_core::io::srgb_encode;
use egui::{Color32, ColorImage};

/// Display value (8-bit sRGB) of one linear value: `v * 2^exposure_ev`, clamped to `[0, 1]`
/// (NaN counts as 0), sRGB-encoded with [`afm_core::io::srgb_encode`] and rounded.
pub fn tone_map_value(linear: f32, exposure_ev: f32) -> u8 {
    let x = linear * exposure_ev.exp2();
    let x = if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) };
    (srgb_encode(x) * 255.0).round().clamp(0.0, 255.0) as u8
}

/// [`tone_map_value`] on each channel of a linear RGB pixel.
pub fn tone_map_pixel(linear: [f32; 3], exposure_ev: f32) -> [u8; 3] {
    linear.map(|v| tone_map_value(v, exposure_ev))
}

/// A tone-mapped image of `width x height` linear RGB pixels (row-major, top row first),
/// ready for `egui::Context::load_texture`. Missing pixels (a too short `pixels`) are black.
pub fn tone_map_image(
    width: u32,
    height: u32,
    pixels: &[[f32; 3]],
    exposure_ev: f32,
) -> ColorImage {
    let n = width as usize * height as usize;
    let scale = exposure_ev.exp2();
    let colors = (0..n)
        .map(|k| {
            let p = pixels.get(k).copied().unwrap_or([0.0; 3]);
            // Scale once here, then map with a zero exposure (2^0 = 1).
            let [r, g, b] = tone_map_pixel(p.map(|v| v * scale), 0.0);
            Color32::from_rgb(r, g, b)
        })
        .collect();
    ColorImage::new([width as usize, height as usize], colors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tone_map_clamps_encodes_and_applies_exposure() {
        assert_eq!(tone_map_value(0.0, 0.0), 0);
        assert_eq!(tone_map_value(1.0, 0.0), 255);
        assert_eq!(tone_map_value(7.0, 0.0), 255);
        assert_eq!(tone_map_value(-1.0, 0.0), 0);
        assert_eq!(tone_map_value(f32::NAN, 0.0), 0);
        assert_eq!(tone_map_value(f32::INFINITY, 0.0), 255);
        // Linear 0.5 is sRGB 0.7354 -> 188.
        assert_eq!(tone_map_value(0.5, 0.0), 188);
        // One stop up turns 0.25 into 0.5.
        assert_eq!(tone_map_value(0.25, 1.0), tone_map_value(0.5, 0.0));
        assert_eq!(tone_map_value(1.0, -1.0), 188);
        assert_eq!(tone_map_pixel([0.0, 0.5, 2.0], 0.0), [0, 188, 255]);
        let img = tone_map_image(2, 1, &[[0.5, 0.0, 1.0], [0.25, 0.25, 0.25]], 1.0);
        assert_eq!(img.size, [2, 1]);
        assert_eq!(img.pixels[0], Color32::from_rgb(255, 0, 255));
        assert_eq!(img.pixels[1], Color32::from_rgb(188, 188, 188));
    }
}
