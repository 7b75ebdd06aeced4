//! `afm-viewer [PATH]`: opens a capture or result folder (or its JSON file) in a window.

use std::path::PathBuf;

use afm_viewer::ViewerApp;

fn main() -> eframe::Result {
    let mut args = std::env::args_os().skip(1);
    let path = args.next().map(PathBuf::from);
    if path
        .as_deref()
        .is_some_and(|p| p.as_os_str() == "-h" || p.as_os_str() == "--help")
    {
        println!("usage: afm-viewer [PATH]\n  PATH: a capture or result folder, or its capture.json / result.json");
        return Ok(());
    }
    if args.next().is_some() {
        eprintln!("usage: afm-viewer [PATH]");
        std::process::exit(2);
    }
    let app = match &path {
        Some(p) => ViewerApp::with_path(p),
        None => ViewerApp::new(),
    };
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("afm viewer")
            .with_inner_size([1280.0, 860.0]),
        ..Default::default()
    };
    eframe::run_native(
        "afm viewer",
        options,
        Box::new(move |_cc| Ok(Box::new(app))),
    )
}
