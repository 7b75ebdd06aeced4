//! Backend selection.

mod common;

use afm_gpu::{select_backend, BackendChoice};

#[test]
fn choices_parse() {
    assert_eq!(
        "auto".parse::<BackendChoice>().unwrap(),
        BackendChoice::Auto
    );
    assert_eq!("CPU".parse::<BackendChoice>().unwrap(), BackendChoice::Cpu);
    assert_eq!(
        " gpu ".parse::<BackendChoice>().unwrap(),
        BackendChoice::Gpu
    );
    let err = "cuda".parse::<BackendChoice>().unwrap_err().to_string();
    assert!(err.contains("cuda"), "{err}");
}

#[test]
fn cpu_is_the_prefiltered_backend() {
    let (backend, why) = select_backend(BackendChoice::Cpu).unwrap();
    assert_eq!(backend.name(), "cpu");
    assert!(why.starts_with("cpu"), "{why}");
}

#[test]
fn gpu_and_auto_follow_the_adapter() {
    let Some(ctx) = common::context() else {
        // No adapter: gpu is an error, auto falls back to the CPU.
        assert!(select_backend(BackendChoice::Gpu).is_err());
        let (backend, why) = select_backend(BackendChoice::Auto).unwrap();
        assert_eq!(backend.name(), "cpu", "{why}");
        return;
    };
    let (backend, why) = select_backend(BackendChoice::Gpu).unwrap();
    assert!(backend.name().starts_with("gpu:"), "{}", backend.name());
    eprintln!("gpu: {why}");
    let (backend, why) = select_backend(BackendChoice::Auto).unwrap();
    eprintln!("auto: {} ({why})", backend.name());
    if ctx.is_software() {
        // lavapipe / llvmpipe: never worth it.
        assert_eq!(backend.name(), "cpu", "{why}");
        assert!(why.contains("software"), "{why}");
    } else {
        // A hardware adapter: decided by the benchmark, which the reason reports.
        assert!(why.contains("ms"), "{why}");
    }
}
