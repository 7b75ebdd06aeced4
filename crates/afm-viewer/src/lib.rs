//! # afm-viewer
//!
//! An egui viewer for afm captures (`capture.json`) and results (`result.json`), see
//! `shared/spec/formats.md`.
//!
//! - A **capture** shows its camera and frames, a frame slider with the decoded frame
//!   (tone-mapped) and the frame's `object_to_world` pose; clicking or hovering a pixel shows
//!   its linear radiance.
//! - A **result** shows the material maps (diffuse albedo, specular albedo, roughness,
//!   valid, confidence) chosen in a combo box, the recovered lighting, and, for the texel
//!   under the pointer (or the last clicked one), its values and a plot of its tabulated NDF;
//!   the free-form `stats` (with an iteration table) sit in a collapsible section.
//!
//! Everything shown is tone-mapped the same way ([`tone_map_value`]): scaled by
//! `2^exposure`, clamped to `[0, 1]` and sRGB-encoded. Decoding and tone mapping happen only
//! when something changes: decoded frames and textures are cached by (path, exposure).
//!
//! [`ViewerApp`] implements [`eframe::App`]; [`ViewerApp::show`] draws it into any
//! [`egui::Ui`], which is what the `egui_kittest` tests drive.

mod document;
mod ndf_plot;
mod tonemap;

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};

use afm_core::capture::{Capture, FrameImage};
use egui::{
    Color32, ColorImage, Context, Image, Pos2, Rect, RichText, Sense, TextureHandle,
    TextureOptions, Ui, Vec2,
};

pub use document::{
    camera_summary, color_summary, fmt_rgb, open_document, Document, MapKind, ResultDoc,
};
pub use ndf_plot::{ndf_curve, paint_ndf, NdfCurve};
pub use tonemap::{tone_map_image, tone_map_pixel, tone_map_value};

/// Most tone-mapped textures kept; the cache is emptied when it would grow beyond.
const MAX_TEXTURES: usize = 32;
/// Most decoded frames kept.
const MAX_FRAMES: usize = 4;
/// The alt text (accessible name) of the capture frame image.
pub const FRAME_IMAGE_LABEL: &str = "frame image";
/// The alt text (accessible name) of the result map image.
pub const MAP_IMAGE_LABEL: &str = "map image";
/// The alt text (accessible name) of the recovered lighting image.
pub const LIGHTING_IMAGE_LABEL: &str = "lighting image";

/// Texel `(x, y)` of a `width x height` image shown in `rect` under the screen position
/// `pos`, or `None` when `pos` is outside `rect`.
pub fn texel_at(rect: Rect, pos: Pos2, width: u32, height: u32) -> Option<(u32, u32)> {
    if !rect.contains(pos) || width == 0 || height == 0 || rect.width() <= 0.0 {
        return None;
    }
    let u = (pos.x - rect.min.x) / rect.width();
    let v = (pos.y - rect.min.y) / rect.height().max(1e-6);
    let x = ((u * width as f32).floor() as i64).clamp(0, width as i64 - 1) as u32;
    let y = ((v * height as f32).floor() as i64).clamp(0, height as i64 - 1) as u32;
    Some((x, y))
}

/// Display size of a `width x height` image in `avail`: texels scaled up (by whole or
/// fractional factors) to fill the width up to `max_side`, never below 24 points high.
fn display_size(width: u32, height: u32, avail: Vec2, max_side: f32) -> Vec2 {
    let (w, h) = (width.max(1) as f32, height.max(1) as f32);
    let limit_w = avail.x.clamp(64.0, max_side);
    let scale = (limit_w / w).min(max_side / h);
    Vec2::new(w * scale, (h * scale).max(24.0))
}

/// Tone-mapped textures, keyed by (source key, exposure bits).
#[derive(Default)]
struct TextureCache {
    map: HashMap<(String, u32), TextureHandle>,
    builds: usize,
}

impl TextureCache {
    fn get(
        &mut self,
        ctx: &Context,
        key: &str,
        exposure_ev: f32,
        build: impl FnOnce() -> ColorImage,
    ) -> TextureHandle {
        let k = (key.to_string(), exposure_ev.to_bits());
        if let Some(t) = self.map.get(&k) {
            return t.clone();
        }
        if self.map.len() >= MAX_TEXTURES {
            self.map.clear();
        }
        self.builds += 1;
        let tex = ctx.load_texture(key, build(), TextureOptions::NEAREST);
        self.map.insert(k, tex.clone());
        tex
    }
}

/// What a pointer interaction on an image found.
struct ImagePick {
    hovered: Option<(u32, u32)>,
    clicked: Option<(u32, u32)>,
}

/// Shows a texture scaled into the available width, sensing clicks; returns the texel under
/// the pointer and the clicked texel.
fn show_pickable_image(
    ui: &mut Ui,
    tex: &TextureHandle,
    (w, h): (u32, u32),
    max_side: f32,
    alt: &str,
) -> ImagePick {
    let size = display_size(w, h, ui.available_size(), max_side);
    let response = ui.add(
        Image::from_texture((tex.id(), size))
            .alt_text(alt)
            .sense(Sense::click()),
    );
    let rect = response.rect;
    let hovered = response.hover_pos().and_then(|p| texel_at(rect, p, w, h));
    let clicked = if response.clicked() {
        response
            .interact_pointer_pos()
            .and_then(|p| texel_at(rect, p, w, h))
    } else {
        None
    };
    ImagePick { hovered, clicked }
}

/// Decoded frames, most recent last.
type FrameCache = VecDeque<(usize, Result<FrameImage, String>)>;

/// Index in `frames` of decoded frame `i` of `c`, decoding it now (and counting that in
/// `decodes`) unless it is cached.
fn decode_cached(frames: &mut FrameCache, decodes: &mut usize, c: &Capture, i: usize) -> usize {
    if let Some(pos) = frames.iter().position(|(k, _)| *k == i) {
        return pos;
    }
    if frames.len() >= MAX_FRAMES {
        frames.pop_front();
    }
    *decodes += 1;
    let img = c
        .load_frame(i)
        .map_err(|e| format!("cannot load frame {i}: {e}"));
    frames.push_back((i, img));
    frames.len() - 1
}

fn error_label(ui: &mut Ui, text: &str) {
    ui.label(RichText::new(text).color(Color32::from_rgb(230, 60, 60)));
}

/// The viewer: a path field, and the opened capture or result.
pub struct ViewerApp {
    path_input: String,
    error: Option<String>,
    doc: Option<Document>,
    opened: Option<PathBuf>,
    exposure_ev: f32,
    frame: usize,
    map: MapKind,
    selected: Option<(u32, u32)>,
    hovered: Option<(u32, u32)>,
    frames: FrameCache,
    decodes: usize,
    textures: TextureCache,
}

impl Default for ViewerApp {
    fn default() -> Self {
        Self::new()
    }
}

impl ViewerApp {
    /// An empty viewer (nothing opened).
    pub fn new() -> Self {
        ViewerApp {
            path_input: String::new(),
            error: None,
            doc: None,
            opened: None,
            exposure_ev: 0.0,
            frame: 0,
            map: MapKind::DiffuseAlbedo,
            selected: None,
            hovered: None,
            frames: VecDeque::new(),
            decodes: 0,
            textures: TextureCache::default(),
        }
    }

    /// A viewer that opens `path` at once (errors are shown in the UI).
    pub fn with_path(path: &Path) -> Self {
        let mut app = Self::new();
        app.open(path);
        app
    }

    /// Opens a capture or result (folder or JSON file). On failure the previous document is
    /// closed and the error (naming `path`) is shown; this never panics.
    pub fn open(&mut self, path: &Path) {
        self.path_input = path.display().to_string();
        self.frames.clear();
        self.textures.map.clear();
        self.frame = 0;
        self.selected = None;
        self.hovered = None;
        match open_document(path) {
            Ok(doc) => {
                self.doc = Some(doc);
                self.opened = Some(path.to_path_buf());
                self.error = None;
            }
            Err(e) => {
                self.doc = None;
                self.opened = None;
                self.error = Some(e);
            }
        }
    }

    /// The error shown, if any.
    pub fn error(&self) -> Option<&str> {
        self.error.as_deref()
    }

    /// The opened document, if any.
    pub fn document(&self) -> Option<&Document> {
        self.doc.as_ref()
    }

    /// The current capture frame index.
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// Selects capture frame `i` (clamped to the frames there are).
    pub fn set_frame(&mut self, i: usize) {
        let n = match &self.doc {
            Some(Document::Capture(c)) => c.frames.len(),
            _ => 1,
        };
        self.frame = i.min(n.saturating_sub(1));
    }

    /// The result map shown.
    pub fn map(&self) -> MapKind {
        self.map
    }

    /// Shows result map `kind`.
    pub fn set_map(&mut self, kind: MapKind) {
        self.map = kind;
    }

    /// The exposure in stops (display value = linear value * 2^exposure).
    pub fn exposure_ev(&self) -> f32 {
        self.exposure_ev
    }

    /// Sets the exposure in stops.
    pub fn set_exposure_ev(&mut self, ev: f32) {
        self.exposure_ev = ev;
    }

    /// The clicked texel (result) or pixel (capture), if any.
    pub fn selected(&self) -> Option<(u32, u32)> {
        self.selected
    }

    /// Selects texel / pixel `(x, y)` as a click would.
    pub fn select(&mut self, xy: Option<(u32, u32)>) {
        self.selected = xy;
    }

    /// How many frames were decoded so far (decoding is cached, so this only grows when a
    /// new frame is shown).
    pub fn frame_decodes(&self) -> usize {
        self.decodes
    }

    /// How many textures were tone-mapped and uploaded so far (cached by path and exposure).
    pub fn texture_builds(&self) -> usize {
        self.textures.builds
    }

    /// Draws the whole viewer into `ui` (a top bar, an inspector on the right and the images
    /// in the centre).
    pub fn show(&mut self, ui: &mut Ui) {
        egui::Panel::top("afm_viewer_top").show(ui, |ui| self.top_bar(ui));
        if self.doc.is_some() {
            egui::Panel::right("afm_viewer_inspector")
                .default_size(380.0)
                .show(ui, |ui| {
                    egui::ScrollArea::vertical().show(ui, |ui| self.inspector(ui));
                });
        }
        egui::CentralPanel::default_margins().show(ui, |ui| {
            egui::ScrollArea::both().show(ui, |ui| self.central(ui));
        });
    }

    fn top_bar(&mut self, ui: &mut Ui) {
        ui.horizontal(|ui| {
            let label = ui.label("path:");
            let field = ui
                .add(
                    egui::TextEdit::singleline(&mut self.path_input)
                        .hint_text("capture or result folder")
                        .desired_width(ui.available_width() - 80.0),
                )
                .labelled_by(label.id);
            let enter = field.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter));
            if ui.button("Open").clicked() || enter {
                let p = PathBuf::from(self.path_input.trim());
                self.open(&p);
            }
        });
        if let Some(e) = &self.error {
            error_label(ui, e);
        }
    }

    fn inspector(&mut self, ui: &mut Ui) {
        let exposure = egui::Slider::new(&mut self.exposure_ev, -10.0..=10.0)
            .step_by(0.25)
            .text("exposure (stops)");
        match &self.doc {
            Some(Document::Capture(c)) => {
                ui.heading("capture");
                ui.label(camera_summary(c));
                ui.label(format!("frames: {}", c.frames.len()));
                ui.label(format!("mesh: {}", c.mesh));
                ui.label(color_summary(c));
                ui.separator();
                ui.add(exposure);
                let last = c.frames.len().saturating_sub(1);
                ui.add(egui::Slider::new(&mut self.frame, 0..=last).text("frame"));
                self.frame = self.frame.min(last);
                self.capture_frame_info(ui);
            }
            Some(Document::Result(r)) => {
                ui.heading("result");
                ui.label(r.points_summary());
                ui.label(format!("capture: {}", r.file.capture));
                ui.label(format!("fresnel_ior: {}", r.file.fresnel_ior));
                ui.label(RichText::new(&r.file.scale_note).small());
                ui.separator();
                ui.add(exposure);
                egui::ComboBox::from_label("map")
                    .selected_text(self.map.name())
                    .show_ui(ui, |ui| {
                        for kind in MapKind::ALL {
                            ui.selectable_value(&mut self.map, kind, kind.name());
                        }
                    });
                self.result_texel_info(ui);
                ui.separator();
                if let Some(Document::Result(r)) = &self.doc {
                    stats_section(ui, &r.file.stats);
                }
            }
            None => {}
        }
    }

    fn capture_frame_info(&mut self, ui: &mut Ui) {
        let Some(Document::Capture(c)) = &self.doc else {
            return;
        };
        let i = self.frame;
        let f = &c.frames[i];
        ui.label(format!("frame {} / {}: {}", i, c.frames.len(), f.file_path));
        if let Some(t) = f.time_s {
            ui.label(format!("time: {t:.3} s"));
        }
        if let Some(m) = &f.mask_path {
            ui.label(format!("mask: {m}"));
        }
        ui.label("object_to_world:");
        let rows = f.object_to_world.transpose().to_cols_array_2d();
        egui::Grid::new("afm_pose").show(ui, |ui| {
            for row in rows {
                for v in row {
                    ui.monospace(format!("{v:>8.4}"));
                }
                ui.end_row();
            }
        });
        ui.separator();
        let shown = self.hovered.or(self.selected);
        let pos = decode_cached(&mut self.frames, &mut self.decodes, c, i);
        {
            if let (Some((x, y)), Ok(img)) = (shown, &self.frames[pos].1) {
                if x < img.width && y < img.height {
                    let k = y as usize * img.width as usize + x as usize;
                    ui.label(format!("pixel ({x}, {y})"));
                    ui.label(format!("radiance: {}", fmt_rgb(img.radiance[k])));
                    ui.label(format!(
                        "valid: {}",
                        if img.valid[k] { "yes" } else { "no" }
                    ));
                }
            } else if shown.is_none() {
                ui.weak("click or hover the frame to inspect a pixel");
            }
        }
    }

    fn result_texel_info(&mut self, ui: &mut Ui) {
        let Some(Document::Result(r)) = &self.doc else {
            return;
        };
        let (w, h) = r.map_size();
        let Some((x, y)) = self
            .hovered
            .or(self.selected)
            .filter(|&(x, y)| x < w && y < h)
        else {
            ui.weak("click or hover a map texel to inspect it");
            return;
        };
        let k = y as usize * w as usize + x as usize;
        ui.label(format!("texel ({x}, {y})"));
        ui.label(format!("value: {}", r.map_value(self.map, k)));
        egui::Grid::new("afm_texel").striped(true).show(ui, |ui| {
            for kind in MapKind::ALL {
                ui.label(format!("{}:", kind.name()));
                ui.label(r.map_value(kind, k));
                ui.end_row();
            }
        });
        let curve = ndf_curve(&r.maps.ndf[k], r.maps.ndf_lambda_rad[k]);
        ui.label(format!(
            "NDF: lambda {:.2} deg, D max {:.4}",
            curve.lambda_deg, curve.d_max
        ));
        paint_ndf(
            ui,
            &curve,
            Vec2::new(ui.available_width().min(360.0), 180.0),
        );
    }

    fn central(&mut self, ui: &mut Ui) {
        let ev = self.exposure_ev;
        let ctx = ui.ctx().clone();
        let mut pick = None;
        match self.doc.take() {
            Some(Document::Capture(c)) => {
                let i = self.frame.min(c.frames.len().saturating_sub(1));
                let pos = decode_cached(&mut self.frames, &mut self.decodes, &c, i);
                let key = c.frame_path(i).display().to_string();
                match &self.frames[pos].1 {
                    Ok(img) => {
                        let tex = self.textures.get(&ctx, &key, ev, || {
                            tone_map_image(img.width, img.height, &img.radiance, ev)
                        });
                        pick = Some(show_pickable_image(
                            ui,
                            &tex,
                            (img.width, img.height),
                            1024.0,
                            FRAME_IMAGE_LABEL,
                        ));
                    }
                    Err(e) => error_label(ui, e),
                }
                self.doc = Some(Document::Capture(c));
            }
            Some(Document::Result(r)) => {
                let (w, h) = r.map_size();
                let key = format!(
                    "{}#{}",
                    r.dir.join(r.map_file(self.map)).display(),
                    self.map.name()
                );
                let map = self.map;
                let tex = self
                    .textures
                    .get(&ctx, &key, ev, || tone_map_image(w, h, &r.map_rgb(map), ev));
                ui.label(format!("{} ({})", map.name(), r.map_file(map)));
                pick = Some(show_pickable_image(
                    ui,
                    &tex,
                    (w, h),
                    768.0,
                    MAP_IMAGE_LABEL,
                ));
                ui.separator();
                ui.label(format!("lighting ({})", r.file.lighting));
                match &r.lighting {
                    Ok(img) => {
                        let key = r.dir.join(&r.file.lighting).display().to_string();
                        let tex = self.textures.get(&ctx, &key, ev, || {
                            tone_map_image(img.width, img.height, &img.data, ev)
                        });
                        let size = display_size(img.width, img.height, ui.available_size(), 768.0);
                        ui.add(
                            Image::from_texture((tex.id(), size)).alt_text(LIGHTING_IMAGE_LABEL),
                        );
                    }
                    Err(e) => error_label(ui, &format!("cannot read the lighting: {e}")),
                }
                self.doc = Some(Document::Result(r));
            }
            None => {
                ui.label("Open a capture folder (capture.json) or a result folder (result.json).");
            }
        }
        if let Some(p) = pick {
            let before = (self.hovered, self.selected);
            self.hovered = p.hovered;
            if p.clicked.is_some() {
                self.selected = p.clicked;
            }
            // The inspector was drawn before the image: show the new texel next pass.
            if (self.hovered, self.selected) != before {
                ui.ctx().request_repaint();
            }
        } else {
            self.hovered = None;
        }
    }
}

/// The `stats` of a result: an iteration table (the union of the iteration objects' keys)
/// and the rest as pretty JSON, in a collapsible section.
fn stats_section(ui: &mut Ui, stats: &serde_json::Value) {
    egui::CollapsingHeader::new("stats")
        .default_open(false)
        .show(ui, |ui| {
            if stats.is_null() || stats.as_object().is_some_and(|o| o.is_empty()) {
                ui.weak("no stats");
                return;
            }
            if let Some(iters) = stats.get("iterations").and_then(|v| v.as_array()) {
                ui.label(format!("iterations: {}", iters.len()));
                let mut keys: Vec<String> = Vec::new();
                for it in iters {
                    if let Some(o) = it.as_object() {
                        for k in o.keys() {
                            if !keys.contains(k) {
                                keys.push(k.clone());
                            }
                        }
                    }
                }
                egui::Grid::new("afm_iterations")
                    .striped(true)
                    .show(ui, |ui| {
                        ui.strong("#");
                        for k in &keys {
                            ui.strong(k);
                        }
                        ui.end_row();
                        for (n, it) in iters.iter().enumerate() {
                            ui.label(n.to_string());
                            for k in &keys {
                                ui.label(it.get(k).map(json_cell).unwrap_or_default());
                            }
                            ui.end_row();
                        }
                    });
            }
            let mut rest = stats.clone();
            if let Some(o) = rest.as_object_mut() {
                o.remove("iterations");
            }
            if !rest.as_object().is_some_and(|o| o.is_empty()) {
                let text = serde_json::to_string_pretty(&rest).unwrap_or_default();
                ui.monospace(text);
            }
        });
}

/// A JSON value as a short table cell.
fn json_cell(v: &serde_json::Value) -> String {
    match v {
        serde_json::Value::Number(n) => match n.as_f64() {
            Some(f) if n.is_f64() => format!("{f:.6}"),
            _ => n.to_string(),
        },
        serde_json::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut Ui, _frame: &mut eframe::Frame) {
        self.show(ui);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texel_at_maps_positions_to_texels() {
        let rect = Rect::from_min_size(Pos2::new(10.0, 10.0), Vec2::new(40.0, 20.0));
        assert_eq!(texel_at(rect, Pos2::new(10.0, 10.0), 4, 2), Some((0, 0)));
        assert_eq!(texel_at(rect, Pos2::new(49.9, 29.9), 4, 2), Some((3, 1)));
        assert_eq!(texel_at(rect, Pos2::new(30.0, 20.0), 4, 2), Some((2, 1)));
        assert_eq!(texel_at(rect, Pos2::new(5.0, 20.0), 4, 2), None);
        assert_eq!(texel_at(rect, Pos2::new(30.0, 20.0), 0, 2), None);
    }

    #[test]
    fn display_size_scales_up_small_maps() {
        let s = display_size(4, 3, Vec2::new(400.0, 300.0), 768.0);
        assert_eq!(s, Vec2::new(400.0, 300.0));
        let s = display_size(100, 1, Vec2::new(400.0, 300.0), 768.0);
        assert_eq!(s, Vec2::new(400.0, 24.0));
    }
}
