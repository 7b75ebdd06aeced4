//! Every WGSL file in the workspace's `shaders/` directory parses and validates with naga
//! (kernels with `brdf.wgsl` prepended, as afm-gpu compiles them), and the shader structs
//! have the byte sizes of their Rust mirrors. Runs without any GPU.

use std::path::PathBuf;

fn shader_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shaders")
}

fn validate(name: &str, source: &str) -> naga::Module {
    validate_with_info(name, source).0
}

fn validate_with_info(name: &str, source: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let module = naga::front::wgsl::parse_str(source)
        .unwrap_or_else(|e| panic!("{name}: parse error:\n{}", e.emit_to_string(source)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: validation error:\n{}", e.emit_to_string(source)));
    (module, info)
}

#[test]
fn every_shader_parses_and_validates() {
    let shared = std::fs::read_to_string(shader_dir().join("brdf.wgsl")).expect("brdf.wgsl");
    let mut files: Vec<PathBuf> = std::fs::read_dir(shader_dir())
        .expect("shaders/ directory")
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
        .collect();
    files.sort();
    assert!(
        files.len() >= 2,
        "expected brdf.wgsl and trace_brute.wgsl, found {files:?}"
    );
    for path in files {
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let own = std::fs::read_to_string(&path).unwrap();
        // The shared file must stand alone; kernels are compiled after it.
        let source = if name == "brdf.wgsl" {
            own
        } else {
            format!("{shared}\n{own}")
        };
        validate(&name, &source);
    }
}

#[test]
fn embedded_kernel_matches_the_files_on_disk() {
    // The crate embeds the shaders at compile time; this catches a stale build or a
    // concatenation that differs from what the validation test checks.
    let dir = shader_dir();
    let shared = std::fs::read_to_string(dir.join("brdf.wgsl")).unwrap();
    let brute = std::fs::read_to_string(dir.join("trace_brute.wgsl")).unwrap();
    assert_eq!(afm_gpu::shaders::BRDF_WGSL, shared);
    assert_eq!(
        afm_gpu::shaders::TRACE_BRUTE_WGSL,
        format!("{shared}\n{brute}")
    );
}

#[test]
fn shader_struct_sizes_match_the_rust_buffers() {
    // The classic host/shader mismatch is a vec3 (16-byte aligned in WGSL, 12 bytes in
    // Rust); naga's layouter gives the WGSL side's true sizes.
    let module = validate("trace_brute.wgsl", afm_gpu::shaders::TRACE_BRUTE_WGSL);
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    for (name, rust_size) in afm_gpu::trace::STRUCT_SIZES {
        let (handle, _) = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("struct {name} not found in trace_brute.wgsl"));
        let wgsl_size = layouter[handle].size as usize;
        assert_eq!(
            wgsl_size, rust_size,
            "struct {name}: WGSL {wgsl_size} vs Rust {rust_size} bytes"
        );
    }
}

#[test]
fn kernels_translate_to_spirv() {
    // Valid WGSL can still trip naga's SPIR-V writer (the Vulkan path wgpu takes): an
    // early version of brdf.wgsl did, with a panic inside pipeline creation. Checking it
    // here catches that on machines without any GPU.
    let (module, info) = validate_with_info("trace_brute.wgsl", afm_gpu::shaders::TRACE_BRUTE_WGSL);
    let words =
        naga::back::spv::write_vec(&module, &info, &naga::back::spv::Options::default(), None)
            .unwrap_or_else(|e| panic!("trace_brute.wgsl: SPIR-V output failed: {e}"));
    assert!(words.len() > 100);
}
