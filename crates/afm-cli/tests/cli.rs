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
        synth_patchwork(&cap, TINY);
        cap
    })
}

/// `afm synth` of a two-cell patchwork sphere into `cap` with the size options `size`.
fn synth_patchwork(cap: &Path, size: &[&str]) {
    let mut args = vec![
        "synth",
        "--out",
        s(cap),
        "--force",
        "--material",
        "patchwork",
        "--cells",
        "2",
    ];
    args.extend_from_slice(size);
    let stdout = ok(&args);
    assert!(stdout.contains("seconds:"), "{stdout}");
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
    eval_against(result, &capture().join("truth"), "3", report)
}

/// `afm eval RESULT --truth TRUTH` on `views` novel views at 16 texels per edge, its report.
fn eval_against(result: &Path, truth: &Path, views: &str, report: &Path) -> Value {
    let stdout = ok(&[
        "eval",
        s(result),
        "--truth",
        s(truth),
        "--views",
        views,
        "--env-n",
        "16",
        "--out",
        s(report),
    ]);
    assert!(stdout.contains("diffuse albedo"), "{stdout}");
    read_json(report)
}

#[test]
fn eval_shades_as_the_capture_did_unless_told_and_scores_the_truth_exactly_either_way() {
    let dir = tempfile::tempdir().unwrap();
    let score = |truth: &Path, name: &str, extra: &[&str]| -> Value {
        let report = dir.path().join(name);
        let mut args = vec![
            "eval",
            s(truth),
            "--truth",
            s(truth),
            "--views",
            "2",
            "--env",
            "sky",
            "--env-n",
            "16",
            "--out",
            s(&report),
        ];
        args.extend_from_slice(extra);
        ok(&args);
        let r = read_json(&report);
        let e = r["relight"][0]["error"].as_f64().unwrap();
        assert!(e < 1e-4, "{r}");
        assert!(r["relight"][0]["pixels"].as_u64().unwrap() > 0, "{r}");
        r
    };
    // The shared test capture was shaded per point; this one per pixel sample.
    let points = capture().join("truth");
    let cap = dir.path().join("samples-capture");
    let mut args = vec!["synth", "--out", s(&cap), "--shading", "samples"];
    args.extend_from_slice(TINY);
    ok(&args);
    let samples = cap.join("truth");
    assert_eq!(score(&points, "a.json", &[])["shading"], "points");
    assert_eq!(score(&samples, "b.json", &[])["shading"], "samples");
    let told = ["--shading", "points"];
    assert_eq!(score(&samples, "c.json", &told)["shading"], "points");
    let told = ["--shading", "samples"];
    assert_eq!(score(&points, "d.json", &told)["shading"], "samples");
    let err = fails(&[
        "eval",
        s(&points),
        "--truth",
        s(&points),
        "--shading",
        "texels",
    ]);
    assert!(err.contains("texels"), "{err}");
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
    // The capture's points are a UV atlas, so the errors by area are reported too.
    for key in ["diffuse_albedo_by_area", "specular_albedo_by_area"] {
        assert!(r[key]["error"].as_f64().unwrap() < 1e-4, "{key}: {r}");
    }
    assert!(r["ndf"].as_f64().unwrap() < 1e-4, "{r}");
    assert!(r["lighting"].as_f64().unwrap() < 1e-4, "{r}");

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
    // ... and double every third pixel of the lighting's cube cross.
    let cube = altered.join(&file.lighting_cube);
    let mut img = afm_core::io::read_rgb_f32(&cube).unwrap();
    for (i, v) in img.data.iter_mut().enumerate() {
        if i % 3 == 0 {
            *v = v.map(|x| 2.0 * x);
        }
    }
    afm_core::io::write_exr_rgb(&cube, &img).unwrap();
    afm_core::result::write_result(&altered, &file, &maps).unwrap();
    let r = eval(&altered, &dir.path().join("altered.json"));
    assert!(r["lighting"].as_f64().unwrap() > 0.05, "{r}");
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
    assert!(
        r["diffuse_albedo_by_area"]["error"].as_f64().unwrap() > 0.1,
        "{r}"
    );
    assert!(
        r["specular_albedo_by_area"]["error"].as_f64().unwrap() < 1e-4,
        "{r}"
    );

    // The attribution: with the true albedos at one material's points that material's
    // halved albedos are mended and the error falls; the true NDF changes nothing.
    let report = dir.path().join("attributed.json");
    let truth = capture().join("truth");
    ok(&[
        "eval",
        s(&altered),
        "--truth",
        s(&truth),
        "--views",
        "3",
        "--env",
        "sky",
        "--env-n",
        "16",
        "--attribute",
        "--out",
        s(&report),
    ]);
    let r = read_json(&report);
    let base = r["relight"][0]["error"].as_f64().unwrap();
    let rows = r["attribution"].as_array().unwrap();
    // The two-cell patchwork holds all four materials; then the points next to another
    // material, and all points.
    assert_eq!(rows.len(), 6, "{r}");
    let mut best = base;
    let mut albedo_rows = Vec::new();
    for row in rows {
        let ndf = row["with_true_ndf"].as_f64().unwrap();
        assert!((ndf - base).abs() < 1e-9, "{row} against {base}");
        // Only the diffuse albedos were altered: the true specular albedos change nothing.
        let spec = row["with_true_specular_albedo"].as_f64().unwrap();
        assert!((spec - base).abs() < 1e-9, "{row} against {base}");
    }
    let (borders, all) = (&rows[4], &rows[5]);
    assert_eq!(borders["material"], "material borders");
    assert_eq!(all["material"], "all materials");
    let n_valid = rows[..4]
        .iter()
        .map(|row| row["points"].as_u64().unwrap())
        .sum::<u64>();
    assert_eq!(all["points"].as_u64().unwrap(), n_valid);
    // Two cells of four materials on a 24x24 atlas: some points, not most, border another.
    let n_border = borders["points"].as_u64().unwrap();
    assert!(n_border > 0 && 2 * n_border < n_valid, "{borders}");
    // At every point the true albedos, or the true diffuse albedos alone, undo the change
    // (relighting does not read the result's lighting, whose texels were doubled); at the
    // borders alone they mend part of it.
    for key in ["with_true_albedos", "with_true_diffuse_albedo"] {
        let e = all[key].as_f64().unwrap();
        assert!(e < 1e-4, "{key} {e} against {base}");
        let b = borders[key].as_f64().unwrap();
        assert!(b > 1e-3 && b < base, "{key} {b} against {base}");
    }
    for row in &rows[..4] {
        let alb = row["with_true_albedos"].as_f64().unwrap();
        let d = row["with_true_diffuse_albedo"].as_f64().unwrap();
        assert!((alb - d).abs() < 1e-9, "{row}");
        albedo_rows.push(alb);
        best = best.min(alb);
    }
    assert!(best < 0.8 * base, "{r}");
    // Each row mends its own material's points only: were the truth's albedos put at every
    // point, the four rows would be one and the same error. (A row need not fall below
    // the base: the dark metal's halved diffuse albedos hardly show, and mending them moves
    // the scale alignment a little.)
    let spread = albedo_rows.iter().cloned().fold(0.0, f64::max) - best;
    assert!(spread > 0.01 * base, "{albedo_rows:?}");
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

#[test]
fn stage_sim_status_and_move() {
    let out = ok(&["stage", "sim", "status"]);
    assert!(
        out.contains("port: sim") && out.contains("angles:"),
        "{out}"
    );
    let out = ok(&["stage", "sim", "move", "10", "-5"]);
    // The stage reports where it stopped (whole steps of its resolution), not the command.
    let nums: Vec<f64> = out
        .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-'))
        .filter_map(|w| w.parse().ok())
        .collect();
    assert!(
        nums.len() == 2 && (nums[0] - 10.0).abs() < 0.1 && (nums[1] + 5.0).abs() < 0.1,
        "{out}"
    );
    let err = fails(&["stage", "nonsense:/dev/x", "status"]);
    assert!(err.contains("nonsense"), "{err}");
}

#[test]
fn calibrate_rendered_boards_recovers_the_focal_length() {
    use afm_capture::calibrate::{render_board, Board, Intrinsics};
    use afm_capture::linalg::rotation_from_vector;
    use glam::DVec3;
    let dir = tempfile::tempdir().unwrap();
    let imgs = dir.path().join("boards");
    std::fs::create_dir_all(&imgs).unwrap();
    let board = Board::parse("7x5", 0.03).unwrap();
    let truth = Intrinsics {
        w: 320,
        h: 240,
        fl_x: 300.0,
        fl_y: 300.0,
        cx: 161.0,
        cy: 119.0,
        k1: -0.05,
        k2: 0.0,
    };
    let centre = DVec3::new(3.0 * 0.03, 2.0 * 0.03, 0.0);
    for (i, rv) in [
        DVec3::new(0.0, 0.0, 0.1),
        DVec3::new(0.5, 0.0, 0.0),
        DVec3::new(0.0, -0.5, 0.0),
        DVec3::new(0.35, 0.35, -0.2),
        DVec3::new(-0.4, 0.3, 0.1),
    ]
    .iter()
    .enumerate()
    {
        let r = rotation_from_vector(*rv);
        let t = DVec3::new(0.0, 0.0, 0.3 + 0.02 * i as f64) - r * centre;
        render_board(&board, &truth, r, t, 3, 0.01, i as u64)
            .save_png(&imgs.join(format!("b{i}.png")))
            .unwrap();
    }
    let out_json = dir.path().join("intrinsics.json");
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let out = ok(&[
        "calibrate",
        "--images",
        &s(&imgs),
        "--board",
        "7x5",
        "--square",
        "0.03",
        "--out",
        &s(&out_json),
    ]);
    assert!(out.contains("5 views"), "{out}");
    let got = Intrinsics::load(&out_json).unwrap();
    assert!(
        (got.fl_x - 300.0).abs() < 3.0 && (got.fl_y - 300.0).abs() < 3.0,
        "{got:?}"
    );
    // A photo without the board is an error naming it.
    std::fs::write(
        imgs.join("zz_blank.png"),
        std::fs::read(imgs.join("b0.png")).unwrap(),
    )
    .unwrap();
    afm_capture::calibrate::GrayImage::new(320, 240, 0.5)
        .save_png(&imgs.join("zz_blank.png"))
        .unwrap();
    let err = fails(&[
        "calibrate",
        "--images",
        &s(&imgs),
        "--board",
        "7x5",
        "--square",
        "0.03",
        "--out",
        &s(&out_json),
    ]);
    assert!(
        err.contains("zz_blank.png") && err.contains("not found"),
        "{err}"
    );
}

#[test]
fn import_video_writes_a_capture_with_placeholder_poses() {
    let dir = tempfile::tempdir().unwrap();
    let video = dir.path().join("test.mp4");
    let st = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-f",
            "lavfi",
            "-i",
            "testsrc=size=64x48:rate=10",
            "-frames:v",
            "8",
        ])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv444p"])
        .arg(&video)
        .status()
        .expect("ffmpeg must be installed (apt-get install ffmpeg)");
    assert!(st.success());
    let intr = dir.path().join("intrinsics.json");
    afm_capture::calibrate::Intrinsics {
        w: 64,
        h: 48,
        fl_x: 60.0,
        fl_y: 60.0,
        cx: 32.0,
        cy: 24.0,
        k1: -0.1,
        k2: 0.0,
    }
    .save(&intr, None, None)
    .unwrap();
    let mesh = dir.path().join("m.obj");
    afm_core::mesh::Mesh::uv_sphere(1.0, 6, 12)
        .write_obj(&mesh)
        .unwrap();
    let out = dir.path().join("cap");
    let s = |p: &Path| p.to_string_lossy().into_owned();
    ok(&[
        "import-video",
        &s(&video),
        "--mesh",
        &s(&mesh),
        "--camera",
        &s(&intr),
        "--out",
        &s(&out),
        "--every",
        "2",
        "--crop",
        "8,4,48,40",
        "--gamma",
        "2.2",
    ]);
    let cap = afm_core::capture::Capture::load(&out).unwrap();
    assert_eq!(cap.frames.len(), 4);
    assert_eq!((cap.camera.width, cap.camera.height), (48, 40));
    assert!((cap.frames[1].time_s.unwrap() - 0.2).abs() < 1e-6);
    let v: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("capture.json")).unwrap()).unwrap();
    assert_eq!(v["stage"]["pose_source"]["poses"], "placeholder");
    assert_eq!(v["stage"]["transfer"]["gamma"], 2.2);
    // Intrinsics of another size are refused, naming the video.
    afm_capture::calibrate::Intrinsics {
        w: 640,
        h: 480,
        fl_x: 600.0,
        fl_y: 600.0,
        cx: 320.0,
        cy: 240.0,
        k1: 0.0,
        k2: 0.0,
    }
    .save(&intr, None, None)
    .unwrap();
    let err = fails(&[
        "import-video",
        &s(&video),
        "--mesh",
        &s(&mesh),
        "--camera",
        &s(&intr),
        "--out",
        &s(&out),
    ]);
    assert!(err.contains("test.mp4") && err.contains("640x480"), "{err}");
}

#[test]
fn capture_step_and_shoot_on_the_sim_stage_resumes_without_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cap");
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let args = [
        "capture",
        "--stage",
        "sim",
        "--plan",
        "axes=2,frames=6",
        "--camera-cmd",
        "touch {path}",
        "--out",
    ];
    let mut a: Vec<&str> = args.to_vec();
    let o = s(&out);
    a.push(&o);
    ok(&a);
    let log = std::fs::read_to_string(out.join("frames.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 6);
    assert!(out.join("frames/00005.jpg").exists());
    // Without --resume an existing capture is refused; with it nothing is shot twice.
    let err = fails(&a);
    assert!(err.contains("--resume"), "{err}");
    a.push("--resume");
    ok(&a);
    assert_eq!(
        std::fs::read_to_string(out.join("frames.jsonl"))
            .unwrap()
            .lines()
            .count(),
        6
    );
    // A failing camera command names the frame.
    let out2 = s(&dir.path().join("cap2"));
    let err = fails(&[
        "capture",
        "--stage",
        "sim",
        "--plan",
        "axes=1,frames=3",
        "--camera-cmd",
        "false",
        "--out",
        &out2,
    ]);
    assert!(err.contains("frame 0"), "{err}");
}

/// A 10 fps, 8-frame H.264 test video and the intrinsics and mesh to import it with.
fn test_video(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let video = dir.join("test.mp4");
    let st = Command::new("ffmpeg")
        .args([
            "-v",
            "error",
            "-f",
            "lavfi",
            "-i",
            "testsrc=size=64x48:rate=10",
            "-frames:v",
            "8",
        ])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv444p"])
        .arg(&video)
        .status()
        .expect("ffmpeg must be installed (apt-get install ffmpeg)");
    assert!(st.success());
    let intr = dir.join("intrinsics.json");
    afm_capture::calibrate::Intrinsics {
        w: 64,
        h: 48,
        fl_x: 60.0,
        fl_y: 60.0,
        cx: 32.0,
        cy: 24.0,
        k1: 0.0,
        k2: 0.0,
    }
    .save(&intr, None, None)
    .unwrap();
    let mesh = dir.join("m.obj");
    afm_core::mesh::Mesh::uv_sphere(1.0, 6, 12)
        .write_obj(&mesh)
        .unwrap();
    (video, intr, mesh)
}

/// Continuous capture on the simulated stage, then the video merged with its log: each
/// frame gets the angles the stage reported at its time (shifted by the offset), placed by
/// the mount file.
#[test]
fn continuous_capture_log_merges_with_a_video_through_a_mount() {
    use afm_capture::mount::Mount;
    use glam::{DMat4, DQuat, DVec3};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let err = {
        let o = afm(&[
            "capture",
            "--stage",
            "sim",
            "--plan",
            "axes=2,frames=8",
            "--continuous",
            "--speed",
            "100",
            "--sample-ms",
            "20",
            "--out",
            s(&out),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    assert!(
        err.contains("waypoint 4/4 reached") && err.contains("samples"),
        "{err}"
    );
    let log_path = out.join("stage_log.csv");
    let log = afm_capture::video::StageLog::load(&log_path, 0.0).unwrap();
    assert!(log.samples.windows(2).all(|w| w[1].0 > w[0].0));
    // A second run never overwrites the log.
    let again = fails(&[
        "capture",
        "--stage",
        "sim",
        "--continuous",
        "--out",
        s(&out),
    ]);
    assert!(
        again.contains("stage_log.csv") && again.contains("exists"),
        "{again}"
    );

    let (video, intr, mesh) = test_video(dir.path());
    let mount = Mount {
        stage_to_world: DMat4::from_rotation_translation(
            DQuat::from_rotation_x(0.1),
            DVec3::new(0.0, 0.0, 4.0),
        ),
        object_to_platform: DMat4::from_rotation_translation(
            DQuat::from_rotation_y(0.5),
            DVec3::new(0.05, 0.0, 0.0),
        ),
    };
    let mount_path = dir.path().join("mount.json");
    mount.save(&mount_path, None).unwrap();
    let cap = dir.path().join("cap");
    // The video started 1 s after the log: a frame at t is at log time t + 1.
    ok(&[
        "import-video",
        s(&video),
        "--mesh",
        s(&mesh),
        "--camera",
        s(&intr),
        "--out",
        s(&cap),
        "--stage-log",
        s(&log_path),
        "--stage-offset",
        "-1.0",
        "--mount",
        s(&mount_path),
    ]);
    let c = afm_core::capture::Capture::load(&cap).unwrap();
    assert_eq!(c.frames.len(), 8);
    // From log time 0.6 s to 3.18 s the stage slews from pan 0 to the first waypoint at its
    // own 50 deg/s with the tilt already there (-583 steps of 185.1428"): pan = -50 t.
    let tilt = -583.0 * 185.1428 / 3600.0;
    for (k, f) in c.frames.iter().enumerate() {
        let t_log = k as f64 / 10.0 + 1.0;
        let a = afm_capture::Angles::new(-50.0 * t_log, tilt);
        let want = mount.pose(&a).as_mat4();
        assert!(
            f.object_to_world.abs_diff_eq(want, 1e-4),
            "frame {k}: {:?} vs {want:?}",
            f.object_to_world
        );
    }
    let v = read_json(&cap.join("capture.json"));
    assert_eq!(v["stage"]["pose_source"]["mount_calibrated"], true);
    assert_eq!(
        v["stage"]["pose_source"]["angles_deg"]
            .as_array()
            .unwrap()
            .len(),
        8
    );
    // Frames outside the log have no pose: refused, naming the frame.
    let err = fails(&[
        "import-video",
        s(&video),
        "--mesh",
        s(&mesh),
        "--camera",
        s(&intr),
        "--out",
        s(&dir.path().join("cap2")),
        "--stage-log",
        s(&log_path),
        "--stage-offset",
        "100",
    ]);
    assert!(
        err.contains("frame 0") && err.contains("outside the stage log"),
        "{err}"
    );
}

/// `afm register --refine-mount` on a turntable capture with recorded angles: the mount is
/// fitted, written to the capture and to a mount file, and the poses follow the angles.
#[test]
fn register_refine_mount_writes_the_mount_and_stage_poses() {
    use afm_capture::mount::Mount;
    use glam::{DMat4, DQuat, DVec3, Mat4};
    let angles: Vec<afm_capture::Angles> = (0..24)
        .map(|i| afm_capture::Angles::pan(3.0 * i as f64))
        .collect();
    let truth = Mount {
        stage_to_world: DMat4::from_rotation_translation(DQuat::from_rotation_x(0.6), DVec3::ZERO),
        object_to_platform: DMat4::from_rotation_translation(
            DQuat::from_rotation_z(0.3),
            DVec3::new(0.0, 0.0, 0.03),
        ),
    };
    let poses: Vec<Mat4> = angles.iter().map(|a| truth.pose(a).as_mat4()).collect();
    let (cam, mesh, imgs) =
        afm_capture::register::synthetic_textured_frames(160, &poses, 0.01, 4).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let capdir = dir.path().join("cap");
    std::fs::create_dir_all(capdir.join("frames")).unwrap();
    mesh.write_obj(&capdir.join("mesh.obj")).unwrap();
    let mut frames = Vec::new();
    for (i, g) in imgs.iter().enumerate() {
        let path = format!("frames/{i:05}.exr");
        let data = g
            .data
            .iter()
            .map(|v| [afm_core::io::srgb_decode(*v); 3])
            .collect();
        afm_core::io::write_exr_rgb(
            &capdir.join(&path),
            &afm_core::io::RgbImage {
                width: g.width,
                height: g.height,
                data,
            },
        )
        .unwrap();
        frames.push(afm_core::capture::Frame {
            file_path: path,
            object_to_world: Mat4::IDENTITY,
            time_s: None,
            mask_path: None,
        });
    }
    afm_core::capture::Capture {
        dir: capdir.clone(),
        camera: cam,
        mesh: "mesh.obj".into(),
        color: afm_core::capture::ColorEncoding::Linear,
        exposure: 1.0,
        frames,
        stage: Some(serde_json::json!({
            "angles_deg": angles.iter().map(|a| [a.pan_deg, a.tilt_deg]).collect::<Vec<_>>(),
            "pose_source": {"poses": "stage", "mount_calibrated": false},
        })),
        truth: None,
    }
    .save(&capdir)
    .unwrap();
    let first = dir.path().join("first.json");
    let rows: Vec<Vec<f32>> = (0..4)
        .map(|r| poses[0].row(r).to_array().to_vec())
        .collect();
    std::fs::write(
        &first,
        serde_json::json!({ "object_to_world": rows }).to_string(),
    )
    .unwrap();
    let mount_out = dir.path().join("mount.json");
    let stdout = ok(&[
        "register",
        s(&capdir),
        "--first-pose",
        s(&first),
        "--refine-mount",
        "--mount-out",
        s(&mount_out),
    ]);
    assert!(
        stdout.contains("mount refined over 24 frames") && stdout.contains("one rotation axis"),
        "{stdout}"
    );
    let m = Mount::load(&mount_out).unwrap();
    let c = afm_core::capture::Capture::load(&capdir).unwrap();
    let mut worst = 0.0f64;
    for ((f, a), p) in c.frames.iter().zip(&angles).zip(&poses) {
        assert!(f.object_to_world.abs_diff_eq(m.pose(a).as_mat4(), 1e-5));
        let r = glam::DMat3::from_mat4(f.object_to_world.as_dmat4()).transpose()
            * glam::DMat3::from_mat4(p.as_dmat4());
        let ang = glam::DQuat::from_mat3(&r).to_axis_angle().1;
        worst = worst.max(ang.min(std::f64::consts::TAU - ang).to_degrees());
    }
    assert!(
        worst < 1.0,
        "mount poses off the truth by up to {worst} deg"
    );
    let v = read_json(&capdir.join("capture.json"));
    assert_eq!(v["stage"]["pose_source"]["mount_calibrated"], true);
    assert!(v["stage"]["mount"]["fit"]["rms_rotation_deg"]
        .as_f64()
        .is_some());
    // Without recorded angles there is nothing to refine: refused before tracking.
    let mut cap = afm_core::capture::Capture::load(&capdir).unwrap();
    cap.stage = Some(serde_json::json!({"kind": "video"}));
    cap.save(&capdir).unwrap();
    let err = fails(&[
        "register",
        s(&capdir),
        "--first-pose",
        s(&first),
        "--refine-mount",
    ]);
    assert!(err.contains("stage.angles_deg"), "{err}");
}

#[test]
fn oracle_refuses_an_unknown_experiment_before_reading_anything() {
    // The capture does not exist: the name check must come first and say what is valid.
    let err = fails(&[
        "validate",
        "oracle",
        "/nonexistent/capture",
        "--only",
        "ndf,refin",
    ]);
    assert!(err.contains("--only refin"), "{err}");
    assert!(
        err.contains("albedo, ndf, refine, lighting, alternate, init, init-true-diffuse"),
        "{err}"
    );
}

/// `afm reconstruct` on more points than `solve_points`: the alternation runs on a subset,
/// every point gets a material, the summary names the densifying stage and the peak
/// memory, a `--resume` after the last checkpoint (a run killed while densifying) writes
/// the same files (maps, lighting, edges), and one with other `densify_*` keys redoes that
/// pass alone.
#[test]
fn reconstruct_densifies_a_subset_and_resumes_to_the_same_maps() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-densify");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let params = dir.join("params.json");
    std::fs::write(
        &params,
        r#"{"solve_points": 150, "lighting_points": 150, "lighting_rows": 1500}"#,
    )
    .unwrap();
    // The shared capture's 12 frames see no point 8 times: a capture of its own.
    let cap = dir.join("capture");
    synth_patchwork(
        &cap,
        &[
            "--points", "24x24", "--width", "48", "--height", "48", "--frames", "48", "--env-n",
            "16",
        ],
    );
    let out = dir.join("result");
    let invoke = |extra: &[&str]| -> (bool, String) {
        let mut args = vec![
            "reconstruct",
            s(&cap),
            "--out",
            s(&out),
            "--points",
            "24x24",
        ];
        if !extra.contains(&"--params") {
            args.extend_from_slice(&["--params", s(&params)]);
        }
        if !extra.contains(&"--iterations") {
            args.extend_from_slice(&["--iterations", "1"]);
        }
        args.extend_from_slice(extra);
        let o = afm(&args);
        (
            o.status.success(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    let run = |extra: &[&str]| -> String {
        let (succeeded, stderr) = invoke(extra);
        assert!(succeeded, "afm reconstruct {extra:?} failed:\n{stderr}");
        stderr
    };
    // The points the final pass refined, from its summary line.
    let refined = |stderr: &str| -> usize {
        let line = stderr
            .lines()
            .find(|l| l.starts_with("densified "))
            .unwrap_or_else(|| panic!("no densify line in\n{stderr}"));
        let (head, _) = line.split_once(" refined").unwrap();
        head.rsplit(' ').next().unwrap().parse().unwrap()
    };
    let first = run(&[]);
    assert!(
        first.contains("of the 576 points (solve_points)") && first.contains("densifying"),
        "{first}"
    );
    let result = read_json(&out.join("result.json"));
    assert_eq!(result["params"]["solve_points"], 150);
    // The peak memory, in the summary and the statistics: at least the binary's own
    // mapped code, at most the machine's memory.
    if cfg!(target_os = "linux") {
        assert!(first.contains("peak memory"), "{first}");
        let peak = result["stats"]["peak_rss_bytes"].as_f64().unwrap();
        let total_kb: f64 = std::fs::read_to_string("/proc/meminfo")
            .unwrap()
            .lines()
            .find_map(|l| l.strip_prefix("MemTotal:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
            .unwrap();
        assert!(
            peak > 1e6 && peak < total_kb * 1024.0,
            "peak {peak} bytes of {total_kb} kB"
        );
    }
    // Every file the result names: the maps, the lighting and the detected edges.
    let mut files: Vec<String> = result["maps"]
        .as_object()
        .unwrap()
        .values()
        .filter_map(|v| v.as_str().map(String::from))
        .collect();
    for key in ["lighting", "lighting_cube", "edges"] {
        files.push(
            result[key]
                .as_str()
                .unwrap_or_else(|| panic!("{key}"))
                .into(),
        );
    }
    let read_all = || -> Vec<Vec<u8>> {
        files
            .iter()
            .map(|f| std::fs::read(out.join(f)).unwrap())
            .collect()
    };
    let before = read_all();
    let edges = afm_core::io::read_rgb_f32(&out.join(&files[files.len() - 1])).unwrap();
    assert!(
        edges.data.iter().any(|t| t.iter().any(|c| *c > 0.0)),
        "the edge map is empty"
    );
    let second = run(&["--resume"]);
    assert!(second.contains("resuming after iteration 1"), "{second}");
    let after = read_all();
    for (f, (b, a)) in files.iter().zip(before.iter().zip(&after)) {
        assert!(b == a, "a resumed run wrote another {f}");
    }
    // The final pass's parameters may change on resume: that pass alone is redone.
    let redone = dir.join("redone.json");
    std::fs::write(
        &redone,
        r#"{"solve_points": 150, "lighting_points": 150, "lighting_rows": 1500, "densify_refine_ratio": 1.0}"#,
    )
    .unwrap();
    let (succeeded, err) = invoke(&["--resume", "--params", s(&redone)]);
    assert!(
        succeeded && err.contains("resuming after iteration 1"),
        "{err}"
    );
    let result = read_json(&out.join("result.json"));
    assert_eq!(result["params"]["densify_refine_ratio"], 1.0);
    // A lower ratio refines every point the default does and more (the same start).
    assert!(
        refined(&err) > refined(&first),
        "ratio 1 refined {} points, 1.5 {}",
        refined(&err),
        refined(&first)
    );
    // Back to the first parameters: the redo left the checkpoint as it was.
    run(&["--resume"]);
    assert!(
        read_all() == before,
        "the redone pass changed the checkpoint"
    );
    // A resumed run may go on past the checkpoint's iteration limit; any other changed
    // parameter is refused.
    let third = run(&["--resume", "--iterations", "2"]);
    assert!(third.contains("resuming after iteration 1"), "{third}");
    let iterations = read_json(&out.join("result.json"))["stats"]["iterations"]
        .as_array()
        .map(Vec::len);
    assert_eq!(iterations, Some(3), "initialisation and two iterations");
    let (succeeded, err) = invoke(&["--resume", "--seed", "7"]);
    assert!(
        !succeeded && err.contains("checkpoint was made from another"),
        "{err}"
    );
    // The densified result relights (every map loads and renders).
    let report = eval_against(&out, &cap.join("truth"), "2", &dir.join("report.json"));
    assert!(report["relight_mean"].as_f64().unwrap().is_finite());
}

#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_the_command_quietly_not_in_a_panic() {
    // `afm info CAPTURE | head`: the reader is gone before afm writes. The report goes to a
    // pipe whose read end is already closed; afm must stop as any Unix tool does (killed
    // by SIGPIPE, nothing on stderr), not panic in `println!`.
    let dir = tempfile::tempdir().unwrap();
    let cap = dir.path().join("cap");
    let mut args = vec!["synth", "--out", s(&cap), "--material", "homogeneous"];
    args.extend_from_slice(TINY);
    ok(&args);
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let out = Command::new(env!("CARGO_BIN_EXE_afm"))
        .args(["info", s(&cap)])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .expect("cannot start the afm binary");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(!out.status.success(), "{:?}", out.status);
}

#[test]
fn reconstruct_holds_a_given_lighting_and_records_it() {
    // A capture under the procedural studio, reconstructed with that studio given: the
    // result's lighting must be the given one as it came (not normalised or white
    // balanced) times `--lighting-scale`, its parameters must say so, no lighting solve may
    // run (not even the initialisation's), and a resume without the lighting, or with it
    // at another scale, is refused.
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-given-lighting");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cap = dir.join("capture");
    synth_patchwork(
        &cap,
        &[
            "--points",
            "16x16",
            "--width",
            "48",
            "--height",
            "48",
            "--frames",
            "36",
            "--env-n",
            "16",
            "--env-scale",
            "3",
        ],
    );
    let out = dir.join("result");
    let base = [
        "reconstruct",
        s(&cap),
        "--out",
        s(&out),
        "--points",
        "16x16",
        "--iterations",
        "1",
    ];
    // A factor that is not a positive number, or one with no lighting to scale, is refused
    // before anything is read.
    for bad in ["0", "-2", "NaN", "inf"] {
        let flag = format!("--lighting-scale={bad}");
        let mut args = base.to_vec();
        args.extend_from_slice(&["--lighting", "studio", &flag]);
        let err = fails(&args);
        assert!(err.contains("--lighting-scale"), "{bad}: {err}");
    }
    let mut args = base.to_vec();
    args.extend_from_slice(&["--lighting-scale", "3"]);
    let err = fails(&args);
    assert!(err.contains("--lighting"), "{err}");
    // So is a widening of the first NDFs that is not a positive factor.
    let bad_params = dir.join("bad-params.json");
    std::fs::write(&bad_params, r#"{"init_lighting_widening": -1}"#).unwrap();
    let mut args = base.to_vec();
    args.extend_from_slice(&["--params", s(&bad_params)]);
    let err = fails(&args);
    assert!(err.contains("init_lighting_widening"), "{err}");
    // The probe given at the capture's scale (the synthesis multiplied it by 3).
    let mut args = base.to_vec();
    args.extend_from_slice(&[
        "--lighting",
        "studio",
        "--lighting-n",
        "16",
        "--lighting-scale",
        "3",
    ]);
    let stderr = ok(&args);
    let result = read_json(&out.join("result.json"));
    assert_eq!(result["params"]["lighting_given"], true, "{stderr}");
    let analytic = result["params"]["analytic_lobes"].as_f64().unwrap();
    assert!((analytic - 0.3).abs() < 1e-6, "analytic_lobes {analytic}");
    let gain = result["params"]["specular_min_gain_global"]
        .as_f64()
        .unwrap();
    let own = result["params"]["specular_min_gain_own_lighting"]
        .as_f64()
        .unwrap();
    assert_eq!(
        gain, own,
        "the selection's threshold under a given lighting"
    );
    let history = &result["stats"]["iterations"];
    assert!(
        history
            .as_array()
            .unwrap()
            .iter()
            .all(|h| h["lighting_levels"]
                .as_array()
                .is_some_and(|l| l.is_empty())),
        "a lighting solve ran: {history}"
    );
    // The written lighting is the procedural studio times the given 3, as the result
    // stores it (at `lighting_max_n`) and up to the EXR's half floats.
    let written = afm_core::io::read_envmap_equirect(&out.join("lighting.exr")).unwrap();
    let studio = afm_core::envmap::Procedural::Studio
        .to_cubemap(16)
        .resampled(afm_core::recon::Params::default().lighting_max_n);
    let (w, h, mut want) = studio.to_equirect(512);
    for v in &mut want {
        *v *= 3.0;
    }
    assert_eq!((written.width as usize, written.height as usize), (w, h));
    let (num, den) = written
        .data
        .iter()
        .zip(&want)
        .fold((0.0f64, 0.0f64), |(n, d), (a, b)| {
            let a = glam::Vec3::from_array(*a);
            (
                n + ((a - *b).length_squared() as f64),
                d + b.length_squared() as f64,
            )
        });
    assert!(
        (num / den).sqrt() < 1e-3,
        "written lighting differs: {}",
        (num / den).sqrt()
    );
    // Resuming without the lighting is another parameter set, and with another lighting
    // another run.
    let mut resume = base.to_vec();
    resume.push("--resume");
    let err = fails(&resume);
    assert!(err.contains("checkpoint"), "{err}");
    resume.extend_from_slice(&["--lighting", "sky", "--lighting-n", "16"]);
    let err = fails(&resume);
    assert!(err.contains("another lighting"), "{err}");
    // The same probe at another scale is another lighting too.
    let mut resume = base.to_vec();
    resume.extend_from_slice(&["--resume", "--lighting", "studio", "--lighting-n", "16"]);
    let err = fails(&resume);
    assert!(err.contains("another lighting"), "{err}");
}

#[test]
fn a_diffuse_only_reconstruction_solves_its_albedos_over_pixel_footprints() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-footprint");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let cap = dir.join("capture");
    ok(&[
        "synth",
        "--out",
        s(&cap),
        "--material",
        "diffuse-patchwork",
        "--cells",
        "2",
        "--camera",
        "ortho",
        "--points",
        "16x16",
        "--width",
        "64",
        "--height",
        "64",
        "--frames",
        "48",
        "--env",
        "studio",
        "--env-n",
        "16",
        "--backend",
        "cpu",
    ]);
    let out = dir.join("result");
    let reconstruct = |extra: &[&str]| -> Output {
        let mut args = vec![
            "reconstruct",
            s(&cap),
            "--out",
            s(&out),
            "--points",
            "16x16",
            "--iterations",
            "2",
        ];
        args.extend_from_slice(extra);
        afm(&args)
    };
    let o = reconstruct(&[]);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("albedo over pixel footprints") && stderr.contains("pixel footprints "),
        "no footprint stage in\n{stderr}"
    );
    let result = read_json(&out.join("result.json"));
    let fp = &result["stats"]["footprint"];
    assert!(fp["rows"].as_u64().unwrap() > 1000, "{fp}");
    let (before, after) = (
        fp["relative_rms_before"].as_f64().unwrap(),
        fp["relative_rms_after"].as_f64().unwrap(),
    );
    assert!(after < 0.5 * before, "{fp}");
    let score = |name: &str| -> f64 {
        let report = eval_against(&out, &cap.join("truth"), "2", &dir.join(name));
        report["diffuse_albedo"]["error"].as_f64().unwrap()
    };
    let with = score("with.json");
    // The same run with the footprint solve off, by resuming (only the end is redone).
    let params = dir.join("off.json");
    let mut p = result["params"].clone();
    p["footprint_samples_per_axis"] = 0.into();
    std::fs::write(&params, p.to_string()).unwrap();
    let o = reconstruct(&["--resume", "--params", s(&params)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(read_json(&out.join("result.json"))["stats"]["footprint"].is_null());
    let without = score("without.json");
    eprintln!("diffuse albedo error: {with:.4} with the footprints, {without:.4} without");
    assert!(
        with < 0.5 * without,
        "diffuse albedo error {with} with the footprints, {without} without"
    );
    // A key out of range is refused, naming it.
    p["footprint_samples_per_axis"] = 100.into();
    std::fs::write(&params, p.to_string()).unwrap();
    let o = reconstruct(&["--resume", "--params", s(&params)]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("footprint_samples_per_axis is 100"),
        "{err}"
    );
}
