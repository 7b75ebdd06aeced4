// Brute-force trace integral (eq. 6): one invocation per query, summing every texel of
// the finest cube map, `acc += f_r (n . wi) * E[k] * solid_angle[k]`, in texel order like
// afm_core::integral::BruteForce::eval_one. Needs brdf.wgsl prepended.

// One texel of the finest map: unit direction in xyz, solid angle (sr) in w, RGB radiance
// in the second vec4 (vec4 rather than vec3 so the Rust layout has no hidden padding).
struct Texel {
    direction_sa: vec4<f32>,
    radiance: vec4<f32>,
}

// One query (48 bytes): world normal and view direction in xyz, the material index and
// explicit padding up to the 16-byte struct alignment.
struct Query {
    normal: vec4<f32>,
    view: vec4<f32>,
    material: u32,
    pad0: u32,
    pad1: u32,
    pad2: u32,
}

@group(0) @binding(0) var<storage, read> env: array<Texel>;
@group(0) @binding(1) var<storage, read> materials: array<Material>;
// Each dispatch binds exactly its chunk of queries and outputs, so the chunk length is
// the array length and no offset uniform is needed.
@group(0) @binding(2) var<storage, read> queries: array<Query>;
@group(0) @binding(3) var<storage, read_write> radiance: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if i >= arrayLength(&queries) {
        return;
    }
    let q = queries[i];
    let n = q.normal.xyz;
    let wo = q.view.xyz;
    var acc = vec3<f32>(0.0);
    if dot(n, wo) > 0.0 {
        // A private copy, so the BRDF helpers can take a function-space pointer.
        var m = materials[q.material];
        let count = arrayLength(&env);
        for (var k = 0u; k < count; k++) {
            let t = env[k];
            let wi = t.direction_sa.xyz;
            if dot(n, wi) <= 0.0 {
                continue;
            }
            acc += microfacet_eval_cos(&m, n, wi, wo) * t.radiance.xyz * t.direction_sa.w;
        }
    }
    radiance[i] = vec4<f32>(acc, 0.0);
}
