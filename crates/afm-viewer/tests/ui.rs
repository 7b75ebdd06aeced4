//! Headless UI tests of the viewer with `egui_kittest`: tiny captures and results are
//! written into a temporary folder with afm-core's writers and opened through the harness.
//! Only `renders_a_result_headless` needs a wgpu adapter (lavapipe will do); it skips with a
//! message when there is none.

use std::path::Path;

use afm_core::camera::Camera;
use afm_core::capture::{Capture, ColorEncoding, Frame};
use afm_core::io::{write_exr_rgb, RgbImage};
use afm_core::points::PointLayout;
use afm_core::result::{write_result, MaterialMaps, ResultFile};
use afm_viewer::{fmt_rgb, tone_map_pixel, MapKind, ViewerApp, FRAME_IMAGE_LABEL, MAP_IMAGE_LABEL};
use egui::accesskit::Role;
use egui_kittest::kittest::Queryable;
use egui_kittest::Harness;
use glam::{Mat4, Vec3};
use serde_json::json;

const W: u32 = 8;
const H: u32 = 6;

/// Radiance of pixel (x, y) of frame `k` of the test capture.
fn frame_pixel(k: usize, x: u32, y: u32) -> [f32; 3] {
    [0.1 * (k + 1) as f32, 0.01 * x as f32, 0.01 * y as f32]
}

/// A 3-frame 8x6 EXR capture in `dir`.
fn write_capture(dir: &Path) {
    std::fs::create_dir_all(dir.join("frames")).unwrap();
    let mut frames = Vec::new();
    for k in 0..3 {
        let mut img = RgbImage::new(W, H);
        for y in 0..H {
            for x in 0..W {
                img.data[(y * W + x) as usize] = frame_pixel(k, x, y);
            }
        }
        let file_path = format!("frames/{k:05}.exr");
        write_exr_rgb(&dir.join(&file_path), &img).unwrap();
        frames.push(Frame {
            file_path,
            object_to_world: Mat4::from_rotation_y(0.5 * k as f32)
                * Mat4::from_translation(Vec3::new(0.0, 0.1 * k as f32, 0.0)),
            time_s: Some(k as f64 * 0.5),
            mask_path: None,
        });
    }
    std::fs::write(dir.join("mesh.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n").unwrap();
    let capture = Capture {
        dir: dir.to_path_buf(),
        camera: Camera::look_at_pinhole(Vec3::new(0.0, 0.0, 3.0), Vec3::ZERO, W, H, 0.8),
        mesh: "mesh.obj".into(),
        color: ColorEncoding::Linear,
        exposure: 1.0,
        frames,
        stage: None,
        truth: None,
    };
    capture.save(dir).unwrap();
}

const MW: u32 = 4;
const MH: u32 = 3;

/// The maps of the test result: every texel different.
fn test_maps() -> MaterialMaps {
    let layout = PointLayout::Uv {
        width: MW,
        height: MH,
    };
    let mut m = MaterialMaps::new(layout);
    for k in 0..m.len() {
        let x = k as f32;
        m.diffuse_albedo[k] = [0.05 * x, 0.2, 0.3];
        m.specular_albedo[k] = [0.04, 0.01 * x, 0.5];
        m.ndf[k] = std::array::from_fn(|s| (32 - s) as f32 * (1.0 + x));
        m.ndf_lambda_rad[k] = 0.5 + 0.01 * x;
        m.roughness[k] = [0.2 + 0.01 * x, 0.3];
        m.valid[k] = k % 3 != 0;
        m.confidence[k] = 10.0 * x;
    }
    m
}

/// A 4x3 UV result with lighting and stats in `dir`.
fn write_test_result(dir: &Path) {
    let maps = test_maps();
    let mut file = ResultFile::new("../capture/capture.json", maps.layout, 1.3);
    file.stats = json!({
        "iterations": [
            {"residual": 0.5, "lighting_change": 0.1},
            {"residual": 0.25, "lighting_change": 0.05}
        ],
        "seconds": {"total": 1.5},
        "backend": "cpu"
    });
    let mut env = RgbImage::new(16, 8);
    for (k, p) in env.data.iter_mut().enumerate() {
        *p = [0.5, 0.02 * (k % 16) as f32, 0.1];
    }
    write_exr_rgb(&dir.join("lighting.exr"), &env).unwrap();
    write_result(dir, &file, &maps).unwrap();
}

fn harness_for(app: ViewerApp) -> Harness<'static, ViewerApp> {
    Harness::builder()
        .with_size(egui::Vec2::new(1400.0, 1000.0))
        .build_ui_state(|ui, app: &mut ViewerApp| app.show(ui), app)
}

#[test]
fn capture_shows_summary_frames_pose_and_pixel_values() {
    let tmp = tempfile::tempdir().unwrap();
    write_capture(tmp.path());
    let mut harness = harness_for(ViewerApp::with_path(tmp.path()));
    harness.run();
    assert_eq!(harness.state().error(), None);
    harness.get_by_label("frames: 3");
    harness.get_by_label("mesh: mesh.obj");
    harness.get_by_label_contains("camera: pinhole 8x6");
    harness.get_by_label("frame 0 / 3: frames/00000.exr");
    harness.get_by_label("time: 0.000 s");
    harness.get_by_label("click or hover the frame to inspect a pixel");

    // Click the middle of the frame: pixel (4, 3).
    harness.get_by_label(FRAME_IMAGE_LABEL).click();
    harness.run();
    assert_eq!(harness.state().selected(), Some((4, 3)));
    harness.get_by_label("pixel (4, 3)");
    harness.get_by_label(&format!("radiance: {}", fmt_rgb(frame_pixel(0, 4, 3))));
    let builds = harness.state().texture_builds();
    assert_eq!(harness.state().frame_decodes(), 1);

    // Move the frame slider to the last frame: the pixel's value and the pose change.
    // Frame 0's pose is the identity.
    assert!(harness.query_by_label("  0.2000").is_none());
    assert!(harness.query_by_label("  0.5403").is_none());
    harness
        .get_by_role_and_label(Role::Slider, "frame")
        .set_value_accesskit(2.0);
    harness.run();
    assert_eq!(harness.state().frame(), 2);
    harness.get_by_label("frame 2 / 3: frames/00002.exr");
    harness.get_by_label(&format!("radiance: {}", fmt_rgb(frame_pixel(2, 4, 3))));
    assert!(harness
        .query_by_label(&format!("radiance: {}", fmt_rgb(frame_pixel(0, 4, 3))))
        .is_none());
    // Frame 2's pose: the translation 0.2 and cos(1 rad) = 0.5403 (twice, in the rotation).
    harness.get_by_label("  0.2000");
    assert_eq!(harness.query_all_by_label("  0.5403").count(), 2);

    // Decoding and tone mapping ran once per new frame, not once per UI pass.
    assert_eq!(harness.state().frame_decodes(), 2);
    assert_eq!(harness.state().texture_builds(), builds + 1);
    harness.run_steps(5);
    assert_eq!(harness.state().frame_decodes(), 2);
    assert_eq!(harness.state().texture_builds(), builds + 1);

    // Back to frame 0: decoded frames are cached too.
    harness.state_mut().set_frame(0);
    harness.run();
    assert_eq!(harness.state().frame_decodes(), 2);
    // A new exposure is a new texture.
    harness.state_mut().set_exposure_ev(1.0);
    harness.run();
    assert_eq!(harness.state().texture_builds(), builds + 2);
}

#[test]
fn result_shows_maps_texel_values_ndf_and_stats() {
    let tmp = tempfile::tempdir().unwrap();
    write_test_result(tmp.path());
    let maps = test_maps();
    let mut harness = harness_for(ViewerApp::with_path(tmp.path()));
    harness.run();
    assert_eq!(harness.state().error(), None);
    harness.get_by_label("points: uv 4x3, valid 8 / 12");
    harness.get_by_label("fresnel_ior: 1.3");
    harness.get_by_label("diffuse albedo (diffuse_albedo.exr)");
    harness.get_by_label("lighting (lighting.exr)");
    harness.get_by_label(afm_viewer::LIGHTING_IMAGE_LABEL);
    harness.get_by_label("click or hover a map texel to inspect it");

    // Click the middle of the map: texel (2, 1), index 6.
    harness.get_by_label(MAP_IMAGE_LABEL).click();
    harness.run();
    harness.get_by_label("texel (2, 1)");
    harness.get_by_label(&format!("value: {}", fmt_rgb(maps.diffuse_albedo[6])));
    harness.get_by_label(&format!(
        "NDF: lambda {:.2} deg, D max {:.4}",
        (0.56f32).to_degrees(),
        32.0 * 7.0
    ));
    harness.get_by_label("valid:");
    harness.get_by_label("no");

    // Hovering another texel shows that one.
    let rect = harness.get_by_label(MAP_IMAGE_LABEL).rect();
    harness.hover_at(rect.left_top() + egui::vec2(1.0, 1.0));
    harness.run();
    harness.get_by_label("texel (0, 0)");
    harness.get_by_label(&format!("value: {}", fmt_rgb(maps.diffuse_albedo[0])));

    // The combo box lists every map; choose roughness.
    harness.get_by_role_and_label(Role::ComboBox, "map").click();
    harness.run();
    {
        let list = harness.get_by_role(Role::ListBox);
        for kind in MapKind::ALL {
            list.get_by_label(kind.name());
        }
    }
    harness
        .get_by_role(Role::ListBox)
        .get_by_label("roughness")
        .click();
    harness.run();
    assert_eq!(harness.state().map(), MapKind::Roughness);
    // The pointer left the map: the clicked texel is shown, now with its roughness.
    harness.get_by_label("texel (2, 1)");
    let rough = format!(
        "GGX alpha {:.4}, Beckmann m {:.4}",
        maps.roughness[6][0], maps.roughness[6][1]
    );
    harness.get_by_label(&format!("value: {rough}"));
    assert!(harness
        .query_by_label(&format!("value: {}", fmt_rgb(maps.diffuse_albedo[6])))
        .is_none());
    harness.get_by_label("roughness (roughness.exr)");

    // Stats: collapsed until clicked, then the iteration table.
    assert!(harness.query_by_label("iterations: 2").is_none());
    harness.get_by_label("stats").click();
    harness.run();
    harness.get_by_label("iterations: 2");
    harness.get_by_label("residual");
    harness.get_by_label("lighting_change");
    harness.get_by_label("0.250000");
}

#[test]
fn invalid_folders_show_an_error_naming_the_path() {
    let tmp = tempfile::tempdir().unwrap();
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let empty_s = empty.display().to_string();

    // Typed into the path field and opened with the button.
    let mut harness = harness_for(ViewerApp::new());
    harness.run();
    harness.get_by_label("path:").focus();
    harness.run();
    harness.get_by_label("path:").type_text(&empty_s);
    harness.run();
    harness.get_by_label("Open").click();
    harness.run();
    let err = harness.state().error().expect("an error").to_string();
    assert!(err.contains(&empty_s), "{err}");
    harness.get_by_label(&err);
    assert!(harness.state().document().is_none());

    // A missing folder and a broken capture.json, given on the "command line".
    let missing = tmp.path().join("does-not-exist");
    let broken = tmp.path().join("broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(
        broken.join("capture.json"),
        r#"{"format": "afm-capture/1", "frames": []}"#,
    )
    .unwrap();
    for path in [missing, broken] {
        let mut harness = harness_for(ViewerApp::with_path(&path));
        harness.run();
        let s = path.display().to_string();
        let err = harness.state().error().expect("an error").to_string();
        assert!(err.contains(&s), "{err}");
        harness.get_by_label_contains(&s);
    }

    // After an error a good folder opens fine and clears it.
    let good = tmp.path().join("capture");
    write_capture(&good);
    let mut harness = harness_for(ViewerApp::with_path(&empty));
    harness.run();
    harness.state_mut().open(&good.join("capture.json"));
    harness.run();
    assert_eq!(harness.state().error(), None);
    harness.get_by_label("frames: 3");
}

#[test]
fn renders_a_result_headless() {
    // Creating the renderer panics when there is no adapter; that is the one reason to skip.
    let renderer = std::panic::catch_unwind(egui_kittest::wgpu::WgpuTestRenderer::new);
    let Ok(renderer) = renderer else {
        println!("skipping renders_a_result_headless: no wgpu adapter available");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    write_test_result(tmp.path());
    let maps = test_maps();
    let mut harness = Harness::builder()
        .with_size(egui::Vec2::new(1400.0, 1000.0))
        .renderer(renderer)
        .with_render_cursor(false)
        .build_ui_state(
            |ui, app: &mut ViewerApp| app.show(ui),
            ViewerApp::with_path(tmp.path()),
        );
    harness.run();
    let rect = harness.get_by_label(MAP_IMAGE_LABEL).rect();
    let image = harness.render().expect("render");
    assert_eq!((image.width(), image.height()), (1400, 1000));
    // The centre of each texel shows its tone-mapped diffuse albedo.
    for y in 0..MH {
        for x in 0..MW {
            let px = rect.min.x + rect.width() * (x as f32 + 0.5) / MW as f32;
            let py = rect.min.y + rect.height() * (y as f32 + 0.5) / MH as f32;
            let got = image.get_pixel(px as u32, py as u32).0;
            let want = tone_map_pixel(maps.diffuse_albedo[(y * MW + x) as usize], 0.0);
            for c in 0..3 {
                assert!(
                    (got[c] as i32 - want[c] as i32).abs() <= 2,
                    "texel ({x}, {y}): rendered {got:?}, expected {want:?}"
                );
            }
        }
    }
}
