// Brute-force trace integral (eq. 6): one invocation per query, summing every texel of
// the finest cube map, `acc += f_r (n . wi) * E[k] * solid_angle[k]`, in texel order like
// afm_core::integral::BruteForce::eval_one, with a lobe core narrower than the texels
// integrated on children under the map's bilinear interpolation as there. Needs
// brdf.wgsl prepended.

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

const PI: f32 = 3.14159265358979323846;
// afm_core::integral::MAX_CORE_SPLIT.
const MAX_CORE_SPLIT: u32 = 4u;

// afm_core::integral::core_split: children per texel edge that resolve a lobe holding
// half its energy within `half_energy_rad` on texels `texel_rad` wide (a power of two,
// at most MAX_CORE_SPLIT).
fn core_split(texel_rad: f32, half_energy_rad: f32) -> u32 {
    let s = u32(max(ceil(texel_rad / max(half_energy_rad, 1e-4)), 1.0));
    var p = 1u;
    while p < s && p < MAX_CORE_SPLIT {
        p = p * 2u;
    }
    return p;
}

// afm_core::cubemap::direction_to_face: the face a direction falls on and its face-plane
// coordinates (s, t) in [-1, 1].
struct FaceCoord {
    face: u32,
    s: f32,
    t: f32,
}

fn direction_to_face(d: vec3<f32>) -> FaceCoord {
    let a = abs(d);
    if a.x >= a.y && a.x >= a.z {
        if d.x > 0.0 {
            return FaceCoord(0u, -d.z / a.x, -d.y / a.x);
        }
        return FaceCoord(1u, d.z / a.x, -d.y / a.x);
    } else if a.y >= a.z {
        if d.y > 0.0 {
            return FaceCoord(2u, d.x / a.y, d.z / a.y);
        }
        return FaceCoord(3u, d.x / a.y, -d.z / a.y);
    } else if d.z > 0.0 {
        return FaceCoord(4u, d.x / a.z, -d.y / a.z);
    }
    return FaceCoord(5u, -d.x / a.z, -d.y / a.z);
}

// afm_core::cubemap::face_to_direction: the unnormalised direction of face coordinates
// (s, t), which may lie outside [-1, 1] (the face's extended plane).
fn face_to_direction(face: u32, s: f32, t: f32) -> vec3<f32> {
    switch face {
        case 0u: {
            return vec3<f32>(1.0, -t, -s);
        }
        case 1u: {
            return vec3<f32>(-1.0, -t, s);
        }
        case 2u: {
            return vec3<f32>(s, 1.0, t);
        }
        case 3u: {
            return vec3<f32>(s, -1.0, -t);
        }
        case 4u: {
            return vec3<f32>(s, -t, 1.0);
        }
        default: {
            return vec3<f32>(-s, -t, -1.0);
        }
    }
}

fn texel_radiance(n: u32, face: u32, i: u32, j: u32) -> vec3<f32> {
    return env[face * n * n + j * n + i].radiance.xyz;
}

// afm_core::cubemap::CubeMap::lookup_on_face: bilinear on one face, clamped to its
// texel centres.
fn lookup_on_face(n: u32, face: u32, s: f32, t: f32) -> vec3<f32> {
    if n == 1u {
        return texel_radiance(n, face, 0u, 0u);
    }
    let nf = f32(n);
    let u = clamp((s + 1.0) * 0.5 * nf - 0.5, 0.0, nf - 1.0);
    let v = clamp((t + 1.0) * 0.5 * nf - 0.5, 0.0, nf - 1.0);
    let i0 = min(u32(floor(u)), n - 2u);
    let j0 = min(u32(floor(v)), n - 2u);
    let fu = u - f32(i0);
    let fv = v - f32(j0);
    return (texel_radiance(n, face, i0, j0) * (1.0 - fu) + texel_radiance(n, face, i0 + 1u, j0) * fu) * (1.0 - fv)
        + (texel_radiance(n, face, i0, j0 + 1u) * (1.0 - fu) + texel_radiance(n, face, i0 + 1u, j0 + 1u) * fu) * fv;
}

// One tap of afm_core::cubemap::CubeMap::lookup: a texel of this face, or, off the
// face, the adjacent face interpolated where the extended plane's texel centre points.
fn lookup_fetch(n: u32, face: u32, i: f32, j: f32) -> vec3<f32> {
    let nf = f32(n);
    if i >= 0.0 && j >= 0.0 && i < nf && j < nf {
        return texel_radiance(n, face, u32(i), u32(j));
    }
    let s = 2.0 * (i + 0.5) / nf - 1.0;
    let t = 2.0 * (j + 0.5) / nf - 1.0;
    let fc = direction_to_face(face_to_direction(face, s, t));
    return lookup_on_face(n, fc.face, fc.s, fc.t);
}

// afm_core::cubemap::CubeMap::lookup: bilinear interpolation, continuous across seams.
fn cube_lookup(n: u32, d: vec3<f32>) -> vec3<f32> {
    let fc = direction_to_face(d);
    let nf = f32(n);
    let u = (fc.s + 1.0) * 0.5 * nf - 0.5;
    let v = (fc.t + 1.0) * 0.5 * nf - 0.5;
    let i0 = floor(u);
    let j0 = floor(v);
    let fu = u - i0;
    let fv = v - j0;
    let a = lookup_fetch(n, fc.face, i0, j0);
    let b = lookup_fetch(n, fc.face, i0 + 1.0, j0);
    let c = lookup_fetch(n, fc.face, i0, j0 + 1.0);
    let e = lookup_fetch(n, fc.face, i0 + 1.0, j0 + 1.0);
    return (a * (1.0 - fu) + b * fu) * (1.0 - fv) + (c * (1.0 - fu) + e * fu) * fv;
}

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
    let co = dot(n, wo);
    if co > 0.0 {
        // A private copy, so the BRDF helpers can take a function-space pointer.
        var m = materials[q.material];
        let count = arrayLength(&env);
        let edge = u32(round(sqrt(f32(count / 6u))));
        // A lobe core narrower than the texels is integrated on children of the texels
        // near the mirror direction (afm_core::integral::BruteForce::eval_one).
        let texel = FRAC_PI_2 / f32(edge);
        let half = m.half_energy_rad;
        let split = core_split(texel, half);
        let r = normalize(2.0 * co * n - wo);
        var cos_core = 2.0;
        if split > 1u {
            cos_core = cos(min(4.0 * half + 1.5 * texel, PI));
        }
        let step = 2.0 / f32(edge * split);
        for (var k = 0u; k < count; k++) {
            let t = env[k];
            let wi = t.direction_sa.xyz;
            if dot(wi, r) >= cos_core {
                // afm_core::integral::texel_children, row by row.
                let face = k / (edge * edge);
                let tj = (k / edge) % edge;
                let ti = k % edge;
                var texel_acc = vec3<f32>(0.0);
                for (var b = 0u; b < split; b++) {
                    let ct = (f32(tj * split + b) + 0.5) * step - 1.0;
                    for (var a = 0u; a < split; a++) {
                        let cs = (f32(ti * split + a) + 0.5) * step - 1.0;
                        let d = face_to_direction(face, cs, ct);
                        let inv_len = 1.0 / length(d);
                        let wc = d * inv_len;
                        if dot(n, wc) > 0.0 {
                            let dw = step * step * inv_len * inv_len * inv_len;
                            texel_acc += microfacet_eval_cos(&m, n, wc, wo) * cube_lookup(edge, wc) * dw;
                        }
                    }
                }
                acc += texel_acc;
                continue;
            }
            if dot(n, wi) <= 0.0 {
                continue;
            }
            acc += microfacet_eval_cos(&m, n, wi, wo) * t.radiance.xyz * t.direction_sa.w;
        }
    }
    radiance[i] = vec4<f32>(acc, 0.0);
}
