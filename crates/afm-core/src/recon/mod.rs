//! The reconstruction of the paper's §4: from the temporal traces of every surface point,
//! recover each point's diffuse albedo, specular albedo and tabulated NDF, and the
//! environment lighting, by alternating
//!
//! 1. [`ndf_fit`] (§4.1) NDF recovery in the temporal-gradient domain around the dominant
//!    edges that [`edges`] detects,
//! 2. [`albedo`] (§4.2) the robust non-negative two-variable albedo fit,
//! 3. [`lighting`] (§4.3) the stochastic random-walk deconvolution of the lighting, coarse
//!    to fine,
//!
//! after the [`init`] (§4.4) bootstrap. Each iteration ends by fixing the global scale (the
//! lighting's mean luminance is 1, the albedos carry the rest) and white-balancing the
//! lighting by the gray-world assumption (§5). The loop stops when the relative change of
//! the objective (eq. 5, as the mean squared residual over the mean squared observation)
//! falls below `Params::convergence_tol` in `Params::convergence_iterations` consecutive
//! iterations, or after `Params::iterations` iterations.
//!
//! The state after every iteration is a [`Checkpoint`]; a run resumed from it ends with
//! the same result as an uninterrupted one because every random choice is seeded from
//! `(seed, iteration)`.

pub mod albedo;
pub mod densify;
pub mod diffuse_lighting;
pub mod edges;
pub mod footprint;
pub mod init;
pub mod lighting;
pub mod low_frequency;
pub mod ndf_fit;
pub mod oracle;
pub mod refine;
pub mod traces;

use crate::brdf::{fresnel_dielectric, Microfacet, ShadowTable, FRESNEL_IOR};
use crate::cubemap::{luminance, CubeGeometry, CubeMap};
use crate::integral::{Lighting, Prefiltered};
use crate::ndf::{TabulatedNdf, NDF_SAMPLES};
use crate::result::MaterialMaps;
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::time::Instant;
pub use traces::TraceSet;

/// The ratio of a Beckmann NDF's 95%-energy angle to its 50% angle (`sqrt(ln 20 / ln 2)`,
/// from `tan^2 theta_e = -m^2 ln(1 - e)`).
pub const BECKMANN_E95_PER_E50: f32 = 2.0789;

/// The angle that stands for an NDF's bandwidth in the coarse-to-fine halt: its
/// `energy` angle, or with `from_core` the smaller of that and the Beckmann-equivalent 95%
/// angle of its core ([`Params::bandwidth_from_core`]).
pub fn bandwidth_angle_rad(ndf: &TabulatedNdf, energy: f32, from_core: bool) -> f32 {
    let e = ndf.energy_angle_rad(energy);
    if from_core {
        e.min(BECKMANN_E95_PER_E50 * ndf.energy_angle_rad(0.5))
    } else {
        e
    }
}

/// Every parameter of the reconstruction; defaults are the paper's where it gives one.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Params {
    /// Maximum number of NDF/albedo/lighting iterations after the initialisation.
    pub iterations: usize,
    /// Stop when the objective changes by less than this fraction ...
    pub convergence_tol: f64,
    /// ... in this many consecutive iterations (not in the paper, which does not say what
    /// converged means). One iteration below the tolerance is often a stall, not the end:
    /// each iteration lowers `tau_r` by 10%, and the edges it adds can move the solution
    /// again. On the demo's patchwork at 48x48 points and 180 frames the objective changed
    /// by 0.80% at the second iteration, then fell by 51% at the third (0.0350 to 0.0171).
    /// Default 2. Checkpoints written before this key ran with 1.
    #[serde(default = "default_one_iteration")]
    pub convergence_iterations: usize,
    pub seed: u64,
    /// Spherical Gaussian blur before the shock filter (sr, §4.1: 0.01).
    pub blur_sr: f32,
    /// Shock filter convergence: relative change per step (§4.1: 1%).
    pub shock_tol: f32,
    /// Which change `shock_tol` bounds ([`edges::ShockStop`]): every texel's (default) or
    /// the map's summed change (the 1D filter's test; 9-16 steps on the measured
    /// lightings; measured and not kept, docs/measurements.md).
    #[serde(default)]
    pub shock_stop: edges::ShockStop,
    /// At most this many shock-filter steps (30). With the default every-texel test this
    /// cap is what stops the filter on every capture measured (that test needs 58-130
    /// steps), so `E_s` is 30 steps of eq. 11; 8 and 100 steps were measured worse.
    pub shock_max_steps: usize,
    /// `tau_r` as a fraction of `max r` in the first iteration (§4.1: 0.1) ...
    pub tau_r_fraction: f32,
    /// ... multiplied by this every iteration (§4.1: 10% lower).
    pub tau_r_decay: f32,
    /// Energy kept by the NDF footprint after the first estimate (§4.4: 95%).
    pub footprint_energy: f32,
    /// The footprint is this many times the first estimate's `footprint_energy` angle
    /// (not in the paper, which keeps the angle itself). The first estimate fits a
    /// hallucinated environment that is the trace itself, already blurred by the lobe, so
    /// it comes out narrow (the metal of the `studio.exr` patchwork: 0.58 of its true 95%
    /// angle), and a footprint at its 95% angle cuts off the tail every later estimate
    /// would need to widen; the diffuse albedo takes the tail's energy instead. 3 lets
    /// the later estimates widen (measured in docs/measurements.md; it was 1.2).
    #[serde(default = "default_footprint_scale")]
    pub footprint_scale: f32,
    /// The initialisation's lighting solve sees the first NDFs widened by this factor
    /// ([`TabulatedNdf::widened`]; not in the paper; 1 leaves them). Those NDFs come out
    /// narrow (see `footprint_scale`), and a lighting solved under lobes too narrow takes
    /// the traces' blur into itself; the alternation then settles in a state of the same
    /// objective that relights worse. The points keep their own NDFs; the bandwidth halt
    /// sees the wider lobes too, so the first lighting stops a level coarser. Default 2
    /// (measured in docs/measurements.md: the issue's 128x128 capture 23.4% to 21.0%).
    #[serde(default = "default_one")]
    pub init_lighting_widening: f32,
    /// Measure the initial NDF's footprint (§4.4's 95% angle, times `footprint_scale`) as in
    /// [`Params::bandwidth_from_core`]: the smaller of the 95%-energy angle and the
    /// Beckmann-equivalent 95% angle of the NDF's core (not in the paper). The first NDF is
    /// fitted with `rho_d = 0` to traces whose slow diffuse ramps the shock filter turns into
    /// edges, so its tail carries the diffuse reflection; a footprint that keeps the tail
    /// lets every later NDF keep mimicking the diffuse albedo.
    pub footprint_from_core: bool,
    /// Energy defining the BRDFs' bandwidth for the coarse-to-fine halt (§4.3: 95%).
    pub bandwidth_energy: f32,
    /// Finest cube map of the lighting (§3: 6 x 128 x 128).
    pub lighting_max_n: usize,
    /// Coarsest level of the coarse-to-fine lighting solve.
    pub lighting_min_n: usize,
    /// The coarse-to-fine solve goes at least this fine even where the current NDFs'
    /// bandwidth would halt it earlier: early NDF estimates are too broad, and a lighting
    /// halted at their bandwidth would keep them so (the sharpness/blur ambiguity of §4).
    pub lighting_floor_n: usize,
    /// Level the lighting is kept at between stages (bilinearly upsampled from the level
    /// solved), so sharp lobes are evaluated against a resolved map.
    pub lighting_store_n: usize,
    /// Measure the BRDFs' bandwidth for the coarse-to-fine halt from the NDFs' half-energy
    /// angle (scaled to the 95% angle of a Beckmann lobe with the same core) where that is
    /// narrower than the 95%-energy angle itself (not in the paper). Heavy tails, true
    /// (GGX) or fitted (a flat tail trades against the diffuse albedo and is barely
    /// constrained by the data), push the 95% angle out while the core stays sharp; a
    /// lighting halted at the tail's bandwidth cannot resolve the core.
    pub bandwidth_from_core: bool,
    /// Later iterations start the coarse-to-fine lighting solve at the finest level the
    /// previous iteration solved, from the previous lighting, instead of at
    /// `lighting_min_n` (not in the paper, which does not say where each iteration's solve
    /// starts). Restarting at the coarsest level throws away the detail the previous
    /// iteration resolved, and the fine levels, where each pass is short, may not rebuild
    /// it. Off by default: measured, it made no difference on a GGX 0.05 sphere (whose
    /// lighting halts at 8 texels per edge anyway) and raised the demo's relit error from
    /// 19.1% to 19.5%.
    pub lighting_warm_start: bool,
    /// Finest level used for edge detection and the NDF design of §4.1. 64 (with the
    /// refinement's `E_s` at 64 too) lowered the 32x32-point `studio.exr` patchwork's relit
    /// error from 13.1% to 11.9% but left the issue's 128x128 capture at 18.9% (18.8%) and
    /// took 1.7 times as long, so 32.
    pub edge_max_n: usize,
    /// Finest level of the enhanced lighting `E_s` the refinement integrates (not in
    /// the paper). Its lobes are fitted in the intensity domain, where the lighting's
    /// resolution shows directly in the NDF's core: at 32 texels per edge (`edge_max_n`,
    /// as before) the sharp glossy material (GGX 0.05) of the issue's 128x128
    /// `studio.exr` patchwork came out 1.45 times too wide, at 64 0.98 times, and the
    /// relit error fell from 18.8% to 17.4% (the 32x32 capture: 13.1% to 11.4%). The
    /// design costs the same (`E_s` is sampled at every level it needs anyway), but more
    /// densified points refine: 256x256 points took 585 s instead of 551 s.
    #[serde(default = "refine_max_n_before_the_key")]
    pub refine_max_n: usize,
    /// Algorithm 1 and eq. 16.
    pub walk: lighting::WalkParams,
    /// Points and observation rows used by the lighting solve (the highest-weighted
    /// points, their frames evenly thinned).
    pub lighting_points: usize,
    pub lighting_rows: usize,
    /// Memory cap of the lighting solve: kernel entries per level (16 bytes each, the
    /// rows and their transpose). A level whose kernel would exceed it (predicted as 4
    /// times the previous level's, the growth measured on every capture so far) solves on
    /// evenly thinned rows instead (not in the paper). Spot's first lighting solve reached
    /// 210 M entries (5 GB peak) at 128 texels per edge; the default 1e8 bounds a level
    /// near 1.6 GB.
    #[serde(default = "no_kernel_cap")]
    pub lighting_max_kernel_entries: usize,
    /// Frame pairs per point the §4.1 solve uses at most (evenly thinned).
    pub ndf_pairs: usize,
    /// Joint intensity-domain refinement of NDF and diffuse albedo after each §4.1
    /// solve ([`refine`]; not in the paper).
    pub refine: bool,
    /// The refinement's lobes integrate the enhanced lighting `E_s` of §4.1 (the lighting
    /// with its edges restored by the shock filter) rather than the current estimate.
    /// Off (lobes under the current lighting, which eq. 5 scores) was measured over seven
    /// cases and not kept: better on two patchworks, worse on the other cases, far worse
    /// under a given lighting (docs/measurements.md).
    pub refine_sharpened: bool,
    /// The lobe consensus of the final maps ([`Solver::lobe_consensus`]; not in the
    /// paper): a point whose lobe differs from the medoid lobe of itself and its
    /// neighbours takes the medoid's NDF where that fits its trace within this relative
    /// excess of its own squared residual. 0: off (as in older parameter files).
    #[serde(default)]
    pub lobe_consensus: f32,
    /// Analytic lobes in the final maps ([`Solver::analytic_lobes`]; not in the paper): a
    /// point takes the best analytic lobe fitted to its trace under the final lighting
    /// where, with its albedos refitted, that leaves at most `1 +` this times its own
    /// lobe's squared residual. 0: off (as in older parameter files).
    #[serde(default)]
    pub analytic_lobes: f32,
    /// The lighting is given (`afm reconstruct --lighting`, e.g. an HDR light probe shot
    /// with the capture) and held fixed ([`Solver::use_given_lighting`]; not in the
    /// paper): no §4.3 solve, no normalisation or white balance, so the albedos come out
    /// in the given lighting's units, and the object-wide model selection is made in
    /// every albedo stage under it.
    #[serde(default)]
    pub lighting_given: bool,
    /// Eq. 17's `rho'` leaves this fraction of the initial lighting's texels at zero (0:
    /// the paper's minimum; see [`init::diffuse_correction`]). Our initial lighting has
    /// over 10% of its texels at exactly zero, so the minimum removes nothing and broad
    /// specular lobes carry the diffuse reflection from then on; 0.3 removes it. Used only
    /// where the initialisation starts from `rho_d = 0` (`diffuse_init` off, or no point
    /// has observations to fit).
    pub diffuse_correction_quantile: f32,
    /// Observations per point the refinement uses at most (evenly thinned).
    pub refine_observations: usize,
    /// Spatial pooling of the refinement (not in the paper): each point's fit of
    /// `Dbar = rho_s D` also takes its neighbours' observations (their own diffuse part
    /// removed), weighted by this times the similarity of the two current lobes; 1 lends
    /// the neighbours together as much weight as the point's own trace, 0 is off.
    /// Neighbouring points mostly share a material, and one trace alone leaves a lobe's
    /// tail poorly determined.
    pub refine_pooling: f32,
    /// Neighbours a point may pool with (nearest in object space).
    pub refine_pool_neighbours: usize,
    /// Width `sigma` of the lobe similarity `exp(-(d / sigma)^2)`, `d` the relative L2
    /// difference of the two lobes ([`refine::lobe_similarity`]).
    pub refine_pool_similarity: f32,
    /// Weight of a second-difference prior on the refined NDF ([`refine::refine_point_pooled`];
    /// not in the paper), relative to the data's mean diagonal. The monotone NNLS alone
    /// returns a staircase where noise or model error leave the shape between the hat
    /// samples open. Off by default: given the true lighting, on a Gaussian 0.06 sphere
    /// under a step edge (384 px), 0.1 lowers the NDF error from 29% to 15% and the relit
    /// error from 4.2% to 2.6%, but in the whole pipeline it gained nothing measurable
    /// (the demo 13.7% -> 15.6%, the Beckmann 0.15 sphere 2.5% -> 2.4%, the diffuse-only
    /// patchwork 4.9% -> 4.8%), and on the issue's 128x128 `studio.exr` patchwork it
    /// doubled the relit error (18.8% -> 36.8%; specular albedo error 15% -> 25%): it
    /// flattens the cores the data leave least determined.
    pub refine_smoothness: f32,
    /// Start from a Lambertian fit ([`init::fit_diffuse`]) instead of the paper's
    /// `rho_d = 0` (not in the paper): the first NDFs, the relative specular albedos and
    /// the initial lighting then come from the traces with that diffuse prediction
    /// removed, and eq. 17 is skipped. With `rho_d = 0` the shock filter sharpens each
    /// trace's slow diffuse ramp into an edge, the first NDF grows a tail wide enough to
    /// explain it (3.6 times the true 95% angle on a Beckmann 0.15 sphere), and the
    /// footprint drawn from it lets every later NDF keep carrying diffuse reflection.
    /// Measured (relit error, 24x24 points, 4 iterations): a GGX 0.05 sphere at 384 px
    /// 16.1% -> 4.1%, a Beckmann 0.15 sphere at 160 px 16.4% -> 4.7%, the demo's patchwork
    /// 17.8% -> 13.8%.
    pub diffuse_init: bool,
    /// Alternations of that fit.
    pub diffuse_init_rounds: usize,
    /// Order of the Lambertian start's shading ([`init::fit_diffuse`]): 2 (nine
    /// harmonics), or 4 (orders 0-2 and 4, eighteen; a Lambertian irradiance has no
    /// order 3). Not in the paper. Under small bright lights order 2 drops a few percent of
    /// the irradiance (4.8% RMS under the procedural studio, 1.6% at order 4), but order 4
    /// also fits part of the highlights: on the 32x32 `studio.exr` patchwork the relit error
    /// rose from 11.4% to 14.8%, on the diffuse-only patchwork (192 px) it fell from 5.1% to
    /// 3.0%. Default 2.
    #[serde(default = "default_two")]
    pub diffuse_init_order: usize,
    /// Pseudo-pairs that pull each point's relative specular albedo (§4.4, Fig. 4b)
    /// towards the common level ([`init::relative_specular_albedo`]; not in the paper): a
    /// point joined to the rest through one chain of crossings otherwise inherits its
    /// errors.
    pub relative_albedo_prior_pairs: f32,
    /// The albedo fit keeps a specular term only where it lowers the diffuse-only
    /// residual by this fraction ([`albedo::fit_albedo_selected`]; 0, the default, always
    /// keeps it: at 0.3 the demo's relit error rose from 17.7% to 19.6% and the
    /// diffuse-only patchwork did not improve, so it is off until the lighting is better).
    pub specular_min_gain: f32,
    /// Object-wide model selection (not in the paper): every albedo stage fits each
    /// point with and without the specular term and keeps the term at every point only
    /// where, summed over all the points fitted, it lowers the RMS residual of the
    /// diffuse-only model by at least this fraction; otherwise `rho_s = 0` everywhere. A
    /// nearly diffuse object otherwise grows broad spurious lobes (`rho_s` about 45 times
    /// the truth's on the ratio-0.05 spheres under `studio.exr`) that relight as
    /// highlights. One decision for the object, unlike [`Params::specular_min_gain`]'s per
    /// point one, keeps the real, poorly fitted lobes of a glossy object (measured in
    /// docs/measurements.md). 0 turns it off; default 0.5. With
    /// [`Params::specular_min_gain_own_lighting`] (the default) the decision is made once,
    /// after the alternation, by that rule instead, and this value only turns it on.
    #[serde(default = "default_specular_min_gain_global")]
    pub specular_min_gain_global: f32,
    /// The object-wide selection made once, after the alternation, against a diffuse-only
    /// model under a lighting of its own (not in the paper; 0 turns it off and
    /// [`Params::specular_min_gain_global`] decides in every albedo stage instead). The
    /// alternation keeps the specular term; after the last iteration a diffuse-only model
    /// is given its own lighting ([`Params::diffuse_only_lighting_n`]) and its albedos
    /// under it, and it replaces the result unless the specular term lowers its RMS
    /// residual in eq. 5's objective ([`Solver::objective`]) by at least this fraction.
    /// Compared under the specular model's lighting in every albedo stage, a diffuse model
    /// also pays for that lighting's errors, and the first lighting of a textured object is
    /// poor: Spot's real coat (GGX 0.15, `rho_s` 2 over its texture) gains only 27.9%
    /// there in the first iteration, a ratio-0.05 sphere 26.9%, and the coat was dropped.
    /// After the alternation, against the diffuse model under its own lighting, Spot's coat
    /// gains 32.0% and the spurious lobes of the ratio-0.05 spheres under `studio.exr`
    /// 15.5-22.2%; default 0.27, between the two. Measured in docs/measurements.md. Checkpoints
    /// written before this key ran with 0.
    #[serde(default)]
    pub specular_min_gain_own_lighting: f32,
    /// Where that selection drops the specular term, each point's diffuse albedo is fitted
    /// to the views with `n . v` at least this (not in the paper; 0 uses every view; a
    /// point with fewer than [`albedo::MIN_DIFFUSE_ONLY_OBSERVATIONS`] such views uses
    /// them all). At grazing views a pixel covers a long strip of surface, so a point's
    /// sample mixes its neighbours' albedos and a range of normals. Measured in
    /// docs/measurements.md. Checkpoints written before this key ran with 0.
    #[serde(default)]
    pub diffuse_only_min_cos_view: f32,
    /// Views with `n . v` below this are not sampled into the traces at all (not in the
    /// paper; [`traces::MIN_COS_VIEW`], 0.2). Near the silhouette a pixel spans a long strip
    /// of surface and a range of normals, and a point's sample mixes them; between 0.1 (the
    /// former cut) and 0.2 lay 98% of the forward model's residual at the truth on a nearly
    /// diffuse sphere, and the lighting solve and the selection fitted it. The twenty
    /// `studio.exr` spheres 12.1% to 9.3% (7.8% with [`lighting::WalkParams::walk_guard`]);
    /// the Fresnel rise those views carry is lost (a 48x48-point procedural-studio
    /// patchwork 15.6% to 19.0% with both). Measured in docs/measurements.md. The CLI
    /// samples the traces with it; checkpoints written before this key ran with 0.1.
    #[serde(default = "legacy_min_cos_view")]
    pub min_cos_view: f32,
    /// Where that selection drops the specular term, the lighting is fitted to the
    /// diffuse observations as a non-negative cube map of this many texels per edge
    /// ([`diffuse_lighting`]; not in the paper; 0 keeps the lighting the initialisation
    /// left). Measured in docs/measurements.md. Checkpoints written before this key ran with 0.
    #[serde(default)]
    pub diffuse_only_lighting_n: usize,
    /// Where every point is diffuse-only, the diffuse albedos are solved once more at the
    /// end, jointly over neighbouring points with each observation modelled as the pixel
    /// footprint it is ([`footprint`]; not in the paper): the atlas's interpolation averaged
    /// over this many samples per pixel axis (at most 9), then the trace's bilinear taps. 0
    /// keeps the per-point fits. Measured in docs/measurements.md. Checkpoints written before this
    /// key ran with 0.
    #[serde(default)]
    pub footprint_samples_per_axis: u32,
    /// Strength of the prior on each point's split between diffuse and specular albedo
    /// ([`albedo::SplitPrior`]; not in the paper; 0 turns it off): the expected specular
    /// fraction is the median over the point and its nearest neighbours of the previous
    /// iteration's. It decides the split only where the two traces are nearly collinear
    /// (broad lobes under smooth lighting), which eq. 15 leaves to chance. Measured (relit
    /// error, 24x24 points, 4 iterations; 0 -> 0.1): the diffuse-only patchwork 7.9% -> 4.9%
    /// (diffuse albedo 9.1% -> 5.4%; 1.8% away from the cells' edges), the demo 15.5% ->
    /// 13.7%, a GGX 0.02 ratio-20 sphere 31.9% -> 28.8%, a Beckmann 0.15 sphere 2.8% ->
    /// 2.5%; a 16x16-point one 3.1% -> 3.6%. Stronger priors cost the patchworks (at 1.0
    /// with 24 neighbours the demo rose to 19.5%).
    pub albedo_split_prior: f32,
    /// Nearest neighbours (object space, normals within 60 degrees) of that median.
    pub albedo_split_neighbours: usize,
    /// After each lighting solve, reshape the lighting by the order-2 spherical-harmonic
    /// factor that best explains the diffuse-dominated points' observations with the
    /// materials fixed ([`low_frequency`]; not in the paper). Off by default: measured at
    /// 24x24 points and 96 frames, it lowers the diffuse-only patchwork's relit error from
    /// 22.6% to 17.4% (diffuse albedo error 40% to 26%) but raises the demo's from 17.7% to
    /// 23.3%, and it costs about 5 s per iteration there.
    pub low_frequency_lighting: bool,
    /// Observation rows of that correction at most (every seen point, frames evenly
    /// thinned).
    pub low_frequency_rows: usize,
    /// IRLS iterations of the robust albedo fit.
    pub albedo_irls: usize,
    /// Points with fewer valid observations are invalid (never seen well enough).
    pub min_observations: usize,
    /// Keep a point's previous material where the new NDF and albedos fit its trace worse
    /// under the same lighting (not in the paper). The NDF stage works in the gradient
    /// domain on a sharpened lighting, so it does not minimise eq. 5 itself; without this
    /// guard the alternation can raise the objective and oscillate.
    pub monotone_materials: bool,
    /// Above this many points, the alternation runs on an even subset of at most this many
    /// and every point then gets its own material in one pass under the final lighting
    /// ([`densify`]; not in the paper; 0 solves every point in every iteration). The
    /// lighting solve uses at most `lighting_points` points anyway. Measured on the
    /// `studio.exr` patchwork (64x64 points, 360 frames, 192 px, 4 iterations; relit error
    /// under `afm eval`'s default environments): every point solved 16.0% in 432 s, 998
    /// solved 16.6% in 175 s (a difference within what rounding-level changes move it).
    #[serde(default)]
    pub solve_points: usize,
    /// That pass refines a point's own NDF ([`refine`]) where, under its nearest solved
    /// point's NDF (and its own albedos), its relative residual exceeds the solved point's
    /// by more than this factor; elsewhere the neighbour's lobe explains the trace as well
    /// as it explains its own, and the point keeps it. 1 refines almost every point, a
    /// huge value none. Measured as above (998 of 4096 points solved): refining every
    /// point 16.2% (densifying 77 s), 1.5 16.6% (18% of the points refined, 24 s), none
    /// 16.9% (14 s).
    #[serde(default = "default_densify_refine_ratio")]
    pub densify_refine_ratio: f32,
    /// Observations per point that pass's albedo fits use at most (evenly thinned; 0: all).
    /// The pass's cost is these fits; measured as above, 80 instead of all (about 150 per
    /// point) raised the relit error from 16.6% to 16.7% and halved their time. 64 instead
    /// of 80, redoing that pass alone from the checkpoint of the issue's 128x128 capture:
    /// relit 21.84% against 21.69%, and the 256x256-point run's albedo fits about a
    /// quarter faster (see `docs/measurements.md`).
    #[serde(default)]
    pub densify_observations: usize,
    /// Observations per point that pass's NDF refinements use at most (0:
    /// `refine_observations`, as in the alternation); the neighbours it pools with lend
    /// the same number between them. Measured with the checkpoints of three captures
    /// (`--resume` redoes this pass alone), 80 instead of 160: the issue's 256x256-point
    /// run densifies in 298 s instead of 391 s (its NDF part 110 s instead of 202 s),
    /// relit error 24.2% against 24.5%; the issue's 128x128-point capture 23.5% against
    /// 23.8%; Spot 9.02% against 9.01%. 64 (not kept): 22.57% against 21.69% on the
    /// 128x128 capture's checkpoint.
    #[serde(default)]
    pub densify_refine_observations: usize,
}

/// What a checkpoint written before `refine_max_n` existed ran with (`edge_max_n`'s 32),
/// so resuming it under the new default is refused as a change of parameters.
fn refine_max_n_before_the_key() -> usize {
    32
}

/// What a checkpoint written before the kernel cap existed ran with: no cap.
fn no_kernel_cap() -> usize {
    usize::MAX
}

fn default_specular_min_gain_global() -> f32 {
    0.5
}

fn default_one_iteration() -> usize {
    1
}

/// `min_cos_view` of checkpoints made before the key.
fn legacy_min_cos_view() -> f32 {
    0.1
}

fn default_two() -> usize {
    2
}

fn default_footprint_scale() -> f32 {
    3.0
}

/// `init_lighting_widening` of checkpoints made before the key.
fn default_one() -> f32 {
    1.0
}

fn default_densify_refine_ratio() -> f32 {
    1.5
}

impl Params {
    /// Whether an iteration whose objective changed by `relative_change` ends the
    /// alternation, after the iterations in `history`: the change is below
    /// [`Params::convergence_tol`] in this and the [`Params::convergence_iterations`] - 1
    /// iterations before it.
    pub fn converged_after(&self, history: &[IterationStats], relative_change: f64) -> bool {
        let below = |change: f64| change < self.convergence_tol;
        let needed = self.convergence_iterations.max(1);
        // The initialisation's entry (iteration 0) has no change of its own.
        let run_before = history
            .iter()
            .rev()
            .filter(|h| h.iteration >= 1)
            .take_while(|h| below(h.relative_change))
            .count();
        below(relative_change) && run_before + 1 >= needed
    }
}

impl Default for Params {
    fn default() -> Self {
        Params {
            iterations: 4,
            convergence_tol: 0.01,
            convergence_iterations: 2,
            seed: 1,
            blur_sr: 0.01,
            shock_tol: 0.01,
            shock_stop: edges::ShockStop::EveryTexel,
            shock_max_steps: 30,
            tau_r_fraction: 0.1,
            tau_r_decay: 0.9,
            footprint_energy: 0.95,
            footprint_scale: default_footprint_scale(),
            init_lighting_widening: 2.0,
            footprint_from_core: false,
            bandwidth_energy: 0.95,
            lighting_max_n: 128,
            lighting_min_n: 8,
            lighting_floor_n: 8,
            lighting_store_n: 64,
            lighting_warm_start: false,
            bandwidth_from_core: true,
            edge_max_n: 32,
            refine_max_n: 64,
            walk: lighting::WalkParams::default(),
            lighting_points: 3000,
            lighting_rows: 12000,
            lighting_max_kernel_entries: 100_000_000,
            ndf_pairs: 96,
            refine: true,
            refine_sharpened: true,
            lobe_consensus: 0.3,
            analytic_lobes: 0.0,
            lighting_given: false,
            diffuse_correction_quantile: 0.3,
            refine_observations: 160,
            refine_pooling: 1.0,
            refine_pool_neighbours: 8,
            refine_pool_similarity: 0.3,
            refine_smoothness: 0.0,
            diffuse_init: true,
            diffuse_init_rounds: 8,
            diffuse_init_order: 2,
            relative_albedo_prior_pairs: 2.0,
            specular_min_gain: 0.0,
            specular_min_gain_global: default_specular_min_gain_global(),
            specular_min_gain_own_lighting: 0.27,
            albedo_split_prior: 0.1,
            albedo_split_neighbours: 8,
            low_frequency_lighting: false,
            low_frequency_rows: 30000,
            albedo_irls: 4,
            min_observations: 8,
            monotone_materials: true,
            diffuse_only_min_cos_view: 0.5,
            min_cos_view: traces::MIN_COS_VIEW,
            diffuse_only_lighting_n: 8,
            footprint_samples_per_axis: 3,
            solve_points: 1024,
            densify_refine_ratio: default_densify_refine_ratio(),
            densify_observations: 64,
            densify_refine_observations: 80,
        }
    }
}

/// Receives progress reports (the CLI shows them with indicatif).
pub trait Progress: Sync {
    /// A stage of `total` steps starts.
    fn stage(&self, _name: &str, _total: u64) {}
    /// `n` steps of the current stage are done.
    fn advance(&self, _n: u64) {}
    /// A one-line message (iteration summaries).
    fn message(&self, _msg: &str) {}
}

/// Discards progress.
pub struct NoProgress;
impl Progress for NoProgress {}

/// Seconds spent per stage (the paper's breakdown: preprocessing, NDF, albedo, lighting).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct StageSeconds {
    pub preprocessing: f64,
    pub initialisation: f64,
    pub ndf: f64,
    pub albedo: f64,
    pub lighting: f64,
}

/// What one iteration did.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct IterationStats {
    pub iteration: usize,
    /// Mean squared residual over mean squared observation (eq. 5) after the iteration.
    pub objective: f64,
    pub relative_change: f64,
    pub edge_texels: usize,
    pub points_with_edges: usize,
    pub tau_r_fraction: f32,
    pub shock_steps: usize,
    /// Footprint `lambda` (rad): min, median, max over valid points.
    pub lambda_rad: [f32; 3],
    /// 95%-energy angle of the NDFs (rad): 10th percentile, median, 90th percentile.
    pub ndf_energy_angle_rad: [f32; 3],
    pub lighting_levels: Vec<lighting::LevelStats>,
    pub seconds_ndf: f64,
    pub seconds_albedo: f64,
    pub seconds_lighting: f64,
    /// Points whose previous material was kept because the new one fitted worse
    /// ([`Params::monotone_materials`]).
    #[serde(default)]
    pub points_kept: usize,
    /// The lighting fitted to a diffuse-only object's observations
    /// ([`Params::diffuse_only_lighting_n`]), where this iteration fitted one.
    #[serde(default)]
    pub diffuse_only_lighting: Option<diffuse_lighting::DiffuseLightingStats>,
    /// The object-wide selection's decision ([`Params::specular_min_gain_global`]): whether
    /// the specular term was kept (`None` without the selection, or in checkpoints written
    /// before this key).
    #[serde(default)]
    pub specular_kept: Option<bool>,
    /// The specular term's RMS gain in eq. 5's objective over a diffuse-only model under
    /// its own lighting ([`Params::specular_min_gain_own_lighting`]), where this iteration
    /// measured it.
    #[serde(default)]
    pub specular_gain_own_lighting: Option<f64>,
}

/// The per-point unknowns.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PointState {
    pub ndf: [f32; NDF_SAMPLES],
    pub lambda_rad: f32,
    pub rho_d: [f32; 3],
    pub rho_s: [f32; 3],
    /// Seen often enough to be solved.
    pub seen: bool,
    /// The footprint met a dominant edge in some iteration.
    pub crossed_edge: bool,
    /// `sum |grad E_s|` over the footprint in the last NDF solve (`w_c`).
    pub edge_strength: f32,
}

impl PointState {
    /// The point's NDF.
    pub fn ndf(&self) -> TabulatedNdf {
        TabulatedNdf {
            lambda_rad: self.lambda_rad,
            samples: self.ndf,
        }
    }
}

/// Everything needed to continue a reconstruction after an iteration.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Checkpoint {
    pub format: String,
    pub params: Params,
    /// Identifies the input (point and frame counts and a checksum of the traces).
    pub input_signature: String,
    /// Iterations completed (0 = initialisation done).
    pub iteration: usize,
    pub tau_r_fraction: f32,
    pub lighting_n: usize,
    pub lighting: Vec<[f32; 3]>,
    pub points: Vec<PointState>,
    pub history: Vec<IterationStats>,
    pub seconds: StageSeconds,
    pub converged: bool,
    /// The last iteration's dominant edges (`edges_n` texels per face edge; empty before
    /// the first iteration and in checkpoints written before the key), so that a run
    /// resumed after its last iteration writes the same edge map.
    #[serde(default)]
    pub edges_n: usize,
    /// `6 * edges_n^2` texels of that map, face-major as in [`CubeMap`].
    #[serde(default)]
    pub edges: Vec<[f32; 3]>,
}

impl Checkpoint {
    /// Puts `env` in as the lighting, as it is (no normalisation).
    pub fn put_lighting(&mut self, env: &CubeMap) {
        self.lighting_n = env.n;
        self.lighting = env.data.iter().map(|v| v.to_array()).collect();
    }

    /// The last iteration's dominant edges ([`Reconstruction::edges`]); `None` before the
    /// first iteration or where the checkpoint predates the key.
    pub fn edges_map(&self) -> Option<CubeMap> {
        (self.edges_n > 0 && self.edges.len() == 6 * self.edges_n * self.edges_n).then(|| CubeMap {
            n: self.edges_n,
            data: self.edges.iter().map(|v| Vec3::from_array(*v)).collect(),
        })
    }

    /// Whether resuming this checkpoint under `params` continues the same run: every
    /// parameter must match except `iterations` (a finished run may be continued for
    /// more) and the parameters only the final pass over every point reads
    /// ([`Solver::densify`], [`Solver::finish`]: `densify_refine_ratio`,
    /// `densify_observations`, `densify_refine_observations`, `lobe_consensus`,
    /// `analytic_lobes`; [`Solver::footprint_albedos`]: `footprint_samples_per_axis`),
    /// which may be changed to redo that pass alone.
    pub fn resumable_with(&self, params: &Params) -> bool {
        let mut p = params.clone();
        p.iterations = self.params.iterations;
        p.densify_refine_ratio = self.params.densify_refine_ratio;
        p.densify_observations = self.params.densify_observations;
        p.densify_refine_observations = self.params.densify_refine_observations;
        p.lobe_consensus = self.params.lobe_consensus;
        p.analytic_lobes = self.params.analytic_lobes;
        p.footprint_samples_per_axis = self.params.footprint_samples_per_axis;
        p == self.params
    }
}

/// The largest share of points [`Solver::conserve_energy`] mends; beyond it the given
/// lighting's scale is taken to be wrong instead.
pub const ENERGY_MAX_FAILING: f64 = 0.05;

/// The least lobe distance ([`refine::lobe_distance`]) from its neighbourhood's medoid at
/// which a point's lobe is tried against the medoid's ([`Solver::lobe_consensus`]).
pub const CONSENSUS_MIN_DISTANCE: f32 = 0.15;

/// Checkpoint format tag.
pub const CHECKPOINT_FORMAT: &str = "afm-checkpoint/2";

/// The outcome of a reconstruction.
pub struct Reconstruction {
    pub maps: MaterialMaps,
    pub lighting: CubeMap,
    /// Dominant edges of the last iteration (`|grad_t E_s|` where `r > tau_r`).
    pub edges: CubeMap,
    pub checkpoint: Checkpoint,
}

/// A signature of the traces, so a checkpoint is only resumed on the same input.
pub fn input_signature(traces: &TraceSet) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for (v, ok) in traces.radiance.iter().zip(&traces.valid).step_by(7) {
        for x in [v.x, v.y, v.z, *ok as u8 as f32] {
            h ^= x.to_bits() as u64;
            h = h.wrapping_mul(0x100_0000_01b3);
        }
    }
    format!("{}x{}:{h:016x}", traces.n_points(), traces.n_frames())
}

/// Checks that a capture can be solved at all; the error says why not.
pub fn check_solvable(traces: &TraceSet, params: &Params) -> crate::Result<()> {
    let w = params.init_lighting_widening;
    if !(w.is_finite() && w > 0.0) {
        return Err(crate::Error::invalid(format!(
            "the parameter init_lighting_widening is {w}; it must be a finite positive factor (1 leaves the first NDFs as they are)"
        )));
    }
    let c = params.min_cos_view;
    if !(c.is_finite() && c < 0.9) {
        return Err(crate::Error::invalid(format!(
            "the parameter min_cos_view is {c}; it must be a finite n . v below 0.9 ({} by default)",
            traces::MIN_COS_VIEW
        )));
    }
    if traces.min_cos_view != c {
        return Err(crate::Error::invalid(format!(
            "the traces were sampled at n . v >= {} but the parameter min_cos_view is {c}",
            traces.min_cos_view
        )));
    }
    let s = params.footprint_samples_per_axis;
    if s > footprint::MAX_SAMPLES_PER_AXIS {
        return Err(crate::Error::invalid(format!(
            "the parameter footprint_samples_per_axis is {s}; at most {} samples per pixel axis (0 turns the footprint solve off)",
            footprint::MAX_SAMPLES_PER_AXIS
        )));
    }
    let nf = traces.n_frames();
    if nf < 8 {
        return Err(crate::Error::invalid(format!(
            "the capture has {nf} frames; appearance-from-motion needs a sequence (at least 8, typically hundreds)"
        )));
    }
    let r0 = traces.rotation(0);
    let max_angle = (1..nf)
        .map(|f| {
            let q = glam::Quat::from_mat3(&(traces.rotation(f) * r0.transpose()));
            q.angle_between(glam::Quat::IDENTITY)
        })
        .fold(0.0f32, f32::max);
    if max_angle < 5f32.to_radians() {
        return Err(crate::Error::invalid(format!(
            "the object turns by at most {:.2} degrees over the capture: no motion, so no temporal traces to solve from",
            max_angle.to_degrees()
        )));
    }
    let seen = (0..traces.n_points())
        .filter(|&p| traces.count_valid(p) >= params.min_observations)
        .count();
    if seen == 0 {
        return Err(crate::Error::invalid(format!(
            "no surface point is seen in {} or more frames (check the poses, the camera and the mesh scale)",
            params.min_observations
        )));
    }
    Ok(())
}

fn mirror(n: Vec3, v: Vec3) -> Vec3 {
    (2.0 * n.dot(v) * n - v).normalize()
}

fn percentile(mut v: Vec<f32>, q: f32) -> f32 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f32 * q).round() as usize]
}

/// The valid observations `(frame, trace index)` of point `p`, every `stride`-th of them,
/// offset by the point's rank `m` so that thinned points do not all keep the same frames.
fn thinned_observations(
    tr: &TraceSet,
    p: usize,
    m: usize,
    stride: usize,
) -> impl Iterator<Item = (usize, usize)> + '_ {
    (0..tr.n_frames())
        .map(move |f| (f, tr.index(p, f)))
        .filter(|&(_, i)| tr.valid[i])
        .enumerate()
        .filter(move |(k, _)| (k + 1 + m).is_multiple_of(stride))
        .map(|(_, fi)| fi)
}

/// One point's albedo fit: `rho_d`, `rho_s`, and its squared residual and squared
/// observation.
type FittedAlbedo = (Vec3, Vec3, (f64, f64));

/// One point's albedo fit: the model already chosen, or both for an object-wide choice.
enum AlbedoChoice {
    Chosen(Vec3, Vec3),
    Both(albedo::AlbedoCandidates),
}

/// A point's observations, `n . v` of each, and its fit.
type PointAlbedoFit = (Vec<albedo::AlbedoObservation>, Vec<f32>, AlbedoChoice);

/// The reconstruction driver.
pub struct Solver<'a> {
    pub traces: &'a TraceSet,
    pub params: Params,
    progress: &'a dyn Progress,
    delta: edges::DeltaRotations,
    /// Each point's nearest neighbours, nearest first, as many as the pooled refinement
    /// or the split prior asks for (the points do not move, so found once).
    neighbours: std::sync::OnceLock<Vec<Vec<u32>>>,
}

impl<'a> Solver<'a> {
    /// A solver over `traces`.
    pub fn new(traces: &'a TraceSet, params: Params, progress: &'a dyn Progress) -> Self {
        let rots: Vec<glam::Mat3> = (0..traces.n_frames()).map(|f| traces.rotation(f)).collect();
        let delta = edges::DeltaRotations::new(&rots, 0.2f32.to_radians());
        Solver {
            traces,
            params,
            progress,
            delta,
            neighbours: std::sync::OnceLock::new(),
        }
    }

    /// [`refine::neighbours`] of every point, nearest first: enough for both the pooled
    /// refinement and the split prior, each of which takes its own prefix.
    fn neighbours(&self) -> &[Vec<u32>] {
        self.neighbours.get_or_init(|| {
            let k = self
                .params
                .refine_pool_neighbours
                .max(self.params.albedo_split_neighbours);
            refine::neighbours(&self.traces.points, k, 2.5)
        })
    }

    /// The BRDF of a point's state (shadowing from its NDF when `shadow`).
    pub fn material(p: &PointState, shadow: bool) -> Microfacet {
        let ndf = p.ndf();
        let sh = if shadow {
            ShadowTable::from_ndf(&ndf)
        } else {
            ShadowTable::none()
        };
        Microfacet::with_shadow(
            Vec3::from_array(p.rho_d),
            Vec3::from_array(p.rho_s),
            ndf,
            sh,
        )
    }

    /// Runs the initialisation (§4.4) and the first lighting solve.
    pub fn initialise(&self) -> crate::Result<Checkpoint> {
        self.initialise_with(None)
    }

    /// The initialisation (§4.4) under a given lighting ([`Params::lighting_given`]): the
    /// first NDFs and relative albedos as [`Solver::initialise`] finds them, then the given
    /// lighting in place of the first lighting solve, which is not run, and every albedo
    /// refitted under it ([`Solver::use_given_lighting`]).
    pub fn initialise_under(&self, env: &CubeMap) -> crate::Result<Checkpoint> {
        self.initialise_inner(None, Some(env))
    }

    /// [`Solver::initialise`] with the Lambertian start's diffuse part given (`Some`: the
    /// oracle's experiment with the truth's) instead of fitted.
    pub fn initialise_with(
        &self,
        given_diffuse: Option<init::DiffuseFit>,
    ) -> crate::Result<Checkpoint> {
        self.initialise_inner(given_diffuse, None)
    }

    fn initialise_inner(
        &self,
        given_diffuse: Option<init::DiffuseFit>,
        given_lighting: Option<&CubeMap>,
    ) -> crate::Result<Checkpoint> {
        check_solvable(self.traces, &self.params)?;
        let t0 = Instant::now();
        let tr = self.traces;
        let nf = tr.n_frames();
        let np = tr.n_points();
        // The Lambertian start (off: the paper's rho_d = 0).
        let diffuse = if given_diffuse.is_some() {
            given_diffuse
        } else if self.params.diffuse_init {
            self.progress.stage("initialisation: diffuse fit", 1);
            let per_point: Vec<Vec<(Vec3, Vec3)>> = (0..np)
                .into_par_iter()
                .map(|p| {
                    if tr.count_valid(p) < self.params.min_observations {
                        return Vec::new();
                    }
                    let frames: Vec<usize> =
                        (0..nf).filter(|&f| tr.valid[tr.index(p, f)]).collect();
                    self.normal_radiance_samples(p, &frames, 64)
                })
                .collect();
            let fit = init::fit_diffuse(
                &per_point,
                self.params.diffuse_init_rounds,
                self.params.diffuse_init_order,
            );
            self.progress.advance(1);
            fit
        } else {
            None
        };
        // The traces with the diffuse prediction removed (the whole traces without it).
        let specular_part = |p: usize, f: usize| -> Vec3 {
            let v = tr.radiance[tr.index(p, f)];
            match &diffuse {
                Some(d) => (v - d.predict(p, tr.normal_world(p, f))).max(Vec3::ZERO),
                None => v,
            }
        };
        self.progress.stage("initialisation: first NDFs", np as u64);
        let mut points: Vec<PointState> = (0..np)
            .into_par_iter()
            .map(|p| {
                let seen = tr.count_valid(p) >= self.params.min_observations;
                let mut runs: init::TraceRuns = Vec::new();
                let mut cur = Vec::new();
                for f in 0..nf {
                    let i = tr.index(p, f);
                    if tr.valid[i] {
                        cur.push((
                            init::lum(specular_part(p, f)),
                            mirror(tr.normal_world(p, f), tr.view_world(p, f)),
                        ));
                    } else if !cur.is_empty() {
                        runs.push(std::mem::take(&mut cur));
                    }
                }
                if !cur.is_empty() {
                    runs.push(cur);
                }
                let first = if seen {
                    init::initial_ndf(&runs, self.params.shock_tol, self.params.tau_r_fraction)
                } else {
                    None
                };
                self.progress.advance(1);
                let (ndf, crossed) = match first {
                    Some(ndf) => {
                        let lambda = (self.params.footprint_scale
                            * bandwidth_angle_rad(
                                &ndf,
                                self.params.footprint_energy,
                                self.params.footprint_from_core,
                            ))
                        .clamp(0.02, std::f32::consts::FRAC_PI_2);
                        (ndf.with_lambda(lambda), true)
                    }
                    None => (TabulatedNdf::beckmann(0.3), false),
                };
                PointState {
                    ndf: ndf.samples,
                    lambda_rad: ndf.lambda_rad,
                    rho_d: [0.0; 3],
                    rho_s: [1.0; 3],
                    seen,
                    crossed_edge: crossed,
                    edge_strength: if crossed { 1.0 } else { 0.0 },
                }
            })
            .collect();
        // Relative specular albedos from intersecting traces.
        let samples: Vec<init::MirrorSample> = (0..np)
            .into_par_iter()
            .flat_map_iter(|p| {
                let mut out = Vec::new();
                if !points[p].crossed_edge {
                    return out;
                }
                let vals: Vec<(usize, f32)> = (0..nf)
                    .filter(|&f| tr.valid[tr.index(p, f)])
                    .map(|f| (f, init::lum(specular_part(p, f))))
                    .collect();
                let floor = vals.iter().map(|v| v.1).fold(f32::INFINITY, f32::min);
                let stride = (vals.len() / 120).max(1);
                for &(f, v) in vals.iter().step_by(stride) {
                    out.push(init::MirrorSample {
                        point: p as u32,
                        direction: mirror(tr.normal_world(p, f), tr.view_world(p, f)),
                        value: v - floor,
                    });
                }
                out
            })
            .collect();
        let (rel, _eqs) = init::relative_specular_albedo(
            np,
            &samples,
            32,
            0.03,
            48,
            self.params.relative_albedo_prior_pairs,
        );
        for (p, r) in points.iter_mut().zip(&rel) {
            p.rho_s = [*r; 3];
        }
        // Initial lighting E = I, then Algorithm 1 coarse to fine.
        let n0 = self.params.lighting_min_n;
        let bp: Vec<(Vec3, Vec3, f32)> = (0..np)
            .filter(|&p| points[p].crossed_edge)
            .flat_map(|p| {
                let rho = points[p].rho_s[0].max(1e-6);
                (0..nf).step_by(3).filter_map(move |f| {
                    let i = tr.index(p, f);
                    if !tr.valid[i] {
                        return None;
                    }
                    let n = tr.normal_world(p, f);
                    let v = tr.view_world(p, f);
                    Some((mirror(n, v), specular_part(p, f) / rho, n.dot(v)))
                })
            })
            .collect();
        let e0 = init::back_project(n0, &bp);
        // The Lambertian fit's albedos in the initial lighting's units: carried onto its
        // irradiance, or, where it has none to carry them onto (nothing specular left in
        // the traces: a diffuse-only object), the lighting is the one the shading implies.
        let (e0, diffuse_scale) = match &diffuse {
            Some(d) => match d.scale_to(&e0) {
                Some(k) => (e0, Some(k)),
                None => (d.lighting(n0), Some(Vec3::ONE)),
            },
            None => (e0, None),
        };
        let init_secs = t0.elapsed().as_secs_f64();
        let mut ck = Checkpoint {
            format: CHECKPOINT_FORMAT.into(),
            params: self.params.clone(),
            input_signature: input_signature(tr),
            iteration: 0,
            tau_r_fraction: self.params.tau_r_fraction,
            lighting_n: e0.n,
            lighting: e0.data.iter().map(|v| v.to_array()).collect(),
            points,
            history: Vec::new(),
            seconds: StageSeconds {
                initialisation: init_secs,
                ..Default::default()
            },
            converged: false,
            edges_n: 0,
            edges: Vec::new(),
        };
        if let (Some(d), Some(k)) = (&diffuse, diffuse_scale) {
            for (p, ps) in ck.points.iter_mut().enumerate() {
                if ps.seen {
                    ps.rho_d = (d.rho_d[p] / k).to_array();
                }
            }
        }
        if let Some(env) = given_lighting {
            let t1 = Instant::now();
            self.use_given_lighting(&mut ck, env);
            let objective = self.objective(&ck);
            ck.seconds.albedo += t1.elapsed().as_secs_f64();
            ck.history.push(IterationStats {
                iteration: 0,
                objective,
                ..Default::default()
            });
            self.progress.message(&format!(
                "initialisation: objective {objective:.4} (under the given lighting, no lighting solve)"
            ));
            return Ok(ck);
        }
        let t1 = Instant::now();
        let widening = self.params.init_lighting_widening;
        let wide;
        let lobes = if widening != 1.0 {
            let mut w = ck.clone();
            for ps in &mut w.points {
                let ndf = ps.ndf().widened(widening);
                ps.ndf = ndf.samples;
                ps.lambda_rad = ndf.lambda_rad;
            }
            wide = w;
            &wide
        } else {
            &ck
        };
        let (env, levels) =
            self.solve_lighting(lobes, &e0, diffuse_scale.is_some().then_some(&e0), 0)?;
        // Eq. 17: the diffuse reflection baked into the lighting (where rho_d = 0 so far).
        let (env, rho_correction) = if diffuse_scale.is_some() {
            (env, Vec3::ZERO)
        } else {
            init::diffuse_correction(&env, self.params.diffuse_correction_quantile)
        };
        self.set_lighting(&mut ck, env);
        let mut objective = self.objective(&ck);
        // The Lambertian albedos were carried onto the initial lighting's irradiance; the
        // solve can change that irradiance a great deal (the back-projection's scale is
        // only as good as the relative specular albedos), so carry them onto the solved
        // lighting too, where that fits the traces better.
        if let (Some(d), Some(_)) = (&diffuse, diffuse_scale) {
            if let Some(k) = d.scale_to(&Self::lighting_map(&ck)) {
                let kept = ck.points.clone();
                for (p, ps) in ck.points.iter_mut().enumerate() {
                    if ps.seen {
                        ps.rho_d = (d.rho_d[p] / k).to_array();
                    }
                }
                let rescaled = self.objective(&ck);
                if rescaled < objective {
                    objective = rescaled;
                } else {
                    ck.points = kept;
                }
            }
        }
        ck.seconds.lighting += t1.elapsed().as_secs_f64();
        ck.history.push(IterationStats {
            iteration: 0,
            objective,
            lighting_levels: levels,
            seconds_lighting: t1.elapsed().as_secs_f64(),
            ..Default::default()
        });
        self.progress.message(&format!(
            "initialisation: objective {objective:.4} ({}; eq. 17 diffuse correction rho' = {:.3}, {:.3}, {:.3})",
            match diffuse_scale {
                Some(_) => "Lambertian start",
                None => "rho_d = 0",
            },
            rho_correction.x, rho_correction.y, rho_correction.z
        ));
        Ok(ck)
    }

    /// Replaces the checkpoint's lighting with a given one, held fixed from then on
    /// ([`Params::lighting_given`]): as it comes (no normalisation or white balance), and
    /// every albedo refitted under it (§4.2) so that they are in its units.
    pub fn use_given_lighting(&self, ck: &mut Checkpoint, env: &CubeMap) {
        ck.put_lighting(env);
        self.albedo_stage(ck);
    }

    /// Normalises the lighting (mean luminance 1, gray-world white balance) and rescales
    /// the albedos so that every prediction is unchanged.
    fn set_lighting(&self, ck: &mut Checkpoint, env: CubeMap) {
        let geo = CubeGeometry::new(env.n);
        let total = env.integral(&geo) / (4.0 * std::f32::consts::PI);
        let mean_lum = luminance(total).max(1e-12);
        // Per channel: E_c -> E_c * s_c with s_c = 1 / total_c (each channel's mean 1,
        // hence luminance 1 and gray), albedo_c -> albedo_c / s_c.
        let s = Vec3::new(
            1.0 / total.x.max(1e-12 * mean_lum),
            1.0 / total.y.max(1e-12 * mean_lum),
            1.0 / total.z.max(1e-12 * mean_lum),
        );
        ck.lighting_n = env.n;
        ck.lighting = env.data.iter().map(|v| (*v * s).to_array()).collect();
        for p in &mut ck.points {
            p.rho_d = (Vec3::from_array(p.rho_d) / s).to_array();
            p.rho_s = (Vec3::from_array(p.rho_s) / s).to_array();
        }
    }

    /// Point `p`'s `(world normal, radiance)` at `frames`, evenly thinned to at most
    /// `at_most`.
    fn normal_radiance_samples(
        &self,
        p: usize,
        frames: &[usize],
        at_most: usize,
    ) -> Vec<(Vec3, Vec3)> {
        let tr = self.traces;
        let stride = frames.len().div_ceil(at_most.max(1)).max(1);
        frames
            .iter()
            .step_by(stride)
            .map(|&f| (tr.normal_world(p, f), tr.radiance[tr.index(p, f)]))
            .collect()
    }

    /// A diffuse-only object's lighting ([`diffuse_lighting`]) and every point's albedo
    /// under it: the points' frontal views ([`albedo::frontal_views`], as
    /// [`albedo::fit_diffuse_only`] takes them),
    /// at most 12,000 in all, evenly thinned.
    fn fit_diffuse_only_lighting(
        &self,
        ck: &mut Checkpoint,
    ) -> Option<diffuse_lighting::DiffuseLightingStats> {
        const MAX_ROWS: usize = 12_000;
        let tr = self.traces;
        let min_cos = self.params.diffuse_only_min_cos_view;
        let seen: Vec<usize> = (0..ck.points.len())
            .filter(|&p| ck.points[p].seen)
            .collect();
        if seen.is_empty() {
            return None;
        }
        let per_point = (MAX_ROWS / seen.len()).max(4);
        let point_stride = (seen.len() * per_point).div_ceil(MAX_ROWS).max(1);
        let mut take = vec![false; ck.points.len()];
        for &p in seen.iter().step_by(point_stride) {
            take[p] = true;
        }
        let obs: Vec<diffuse_lighting::PointObservations> = (0..ck.points.len())
            .into_par_iter()
            .map(|p| {
                if !take[p] {
                    return Vec::new();
                }
                let frames: Vec<usize> = (0..tr.n_frames())
                    .filter(|&f| tr.valid[tr.index(p, f)])
                    .collect();
                let cos: Vec<f32> = frames
                    .iter()
                    .map(|&f| tr.normal_world(p, f).dot(tr.view_world(p, f)))
                    .collect();
                let keep = albedo::frontal_views(&cos, min_cos);
                let frames: Vec<usize> = frames
                    .into_iter()
                    .zip(keep)
                    .filter_map(|(f, k)| k.then_some(f))
                    .collect();
                self.normal_radiance_samples(p, &frames, per_point)
            })
            .collect();
        let rho: Vec<Vec3> = ck
            .points
            .iter()
            .map(|p| Vec3::from_array(p.rho_d))
            .collect();
        let t = Instant::now();
        let (env, _, stats) =
            diffuse_lighting::solve(&obs, &rho, self.params.diffuse_only_lighting_n, 4)?;
        self.set_lighting(ck, env);
        self.albedo_stage_only(ck, None, 0, Some(false));
        self.progress.message(&format!(
            "  diffuse-only lighting: {} texels per edge, {} rows, RMS residual {:.4} -> {:.4}, {:.1}s",
            self.params.diffuse_only_lighting_n,
            stats.rows,
            stats.rms_before,
            stats.rms_after,
            t.elapsed().as_secs_f64()
        ));
        Some(stats)
    }

    /// Whether the object-wide selection is made once, after the alternation, against a
    /// diffuse-only model under its own lighting ([`Params::specular_min_gain_own_lighting`])
    /// rather than in every albedo stage under the current lighting.
    fn selection_deferred(&self) -> bool {
        !self.params.lighting_given
            && self.params.specular_min_gain_global > 0.0
            && self.params.specular_min_gain_own_lighting > 0.0
            && self.params.diffuse_only_lighting_n > 0
    }

    /// The deferred object-wide selection ([`Params::specular_min_gain_own_lighting`]),
    /// after the last iteration: a diffuse-only model gets a lighting of its own and its
    /// albedos under it ([`Solver::fit_diffuse_only_lighting`]), and it replaces the
    /// alternation's result unless the specular term lowers its RMS residual in eq. 5's
    /// objective by the fraction asked. Records the decision, the gain and the fit in
    /// `stats` (its objective becomes the chosen model's).
    fn select_model(&self, ck: &mut Checkpoint, stats: &mut IterationStats) {
        // The fit refits every albedo without the specular term (`rho_s = 0`).
        let mut diffuse = ck.clone();
        let Some(lit) = self.fit_diffuse_only_lighting(&mut diffuse) else {
            stats.specular_kept = Some(true);
            return;
        };
        let with = stats.objective;
        let without = self.objective(&diffuse);
        let gain = if without > 0.0 {
            1.0 - (with / without).sqrt()
        } else {
            0.0
        };
        let min_gain = self.params.specular_min_gain_own_lighting;
        let keep = albedo::specular_earns_its_place(with, without, min_gain);
        self.progress.message(&format!(
            "  object-wide selection: against a diffuse model under its own lighting the specular term lowers eq. 5's RMS residual by {:.1}% ({with:.5} against {without:.5}; needed {:.0}%): {}",
            100.0 * gain,
            100.0 * min_gain,
            if keep { "kept" } else { "dropped" }
        ));
        stats.specular_kept = Some(keep);
        stats.specular_gain_own_lighting = Some(gain);
        if !keep {
            ck.points = diffuse.points;
            ck.lighting = diffuse.lighting;
            ck.lighting_n = diffuse.lighting_n;
            stats.diffuse_only_lighting = Some(lit);
            stats.objective = without;
        }
    }

    /// The object-wide selection's decision in the last iteration (`None` before the first,
    /// without the selection, or from a checkpoint written before it was recorded: the
    /// albedo stage then decides afresh).
    fn specular_decision(ck: &Checkpoint) -> Option<bool> {
        ck.history.last().and_then(|h| h.specular_kept)
    }

    /// The checkpoint's lighting as a cube map.
    pub fn lighting_map(ck: &Checkpoint) -> CubeMap {
        CubeMap {
            n: ck.lighting_n,
            data: ck.lighting.iter().map(|v| Vec3::from_array(*v)).collect(),
        }
    }

    /// The lighting weight `w(x) = w_c w_d w_s` of eq. 16 per point (0 for points that
    /// cannot inform the lighting).
    fn lighting_weights(ck: &Checkpoint) -> Vec<f32> {
        let f0 = fresnel_dielectric(1.0, FRESNEL_IOR);
        let max_c = ck
            .points
            .iter()
            .map(|p| p.edge_strength)
            .fold(0.0f32, f32::max)
            .max(1e-12);
        ck.points
            .iter()
            .map(|p| {
                if !p.seen || !p.crossed_edge {
                    return 0.0;
                }
                let w_c = p.edge_strength / max_c;
                let sigma = p.ndf().std_dev_rad().max(1e-3);
                let w_d = 1.0 / sigma;
                // rho_s multiplies a lobe that reflects about F(0) (1.7% at IOR 1.3), so
                // the specular share of the reflected energy is rho_s F0 / (rho_s F0 + rho_d).
                let s = luminance(Vec3::from_array(p.rho_s)) * f0;
                let d = luminance(Vec3::from_array(p.rho_d));
                let w_s = if s + d > 0.0 { s / (s + d) } else { 0.0 };
                w_c * w_d * w_s
            })
            .collect()
    }

    /// The finest lighting level worth solving for: where the texel edge reaches half the
    /// 95%-energy angle of the sharpest tenth of the NDFs (§4.3's bandwidth halt).
    fn lighting_finest_n(&self, ck: &Checkpoint) -> usize {
        let angles: Vec<f32> = ck
            .points
            .iter()
            .filter(|p| p.seen && p.crossed_edge)
            .map(|p| {
                bandwidth_angle_rad(
                    &p.ndf(),
                    self.params.bandwidth_energy,
                    self.params.bandwidth_from_core,
                )
            })
            .collect();
        let a = percentile(angles, 0.1).max(1e-3);
        // A texel edge of a / 2 (incoming-direction lobes are about twice as wide as the
        // NDF, so this is a quarter of the lobe's 95%-energy width).
        let needed = (std::f32::consts::PI / a).ceil() as usize;
        needed
            .next_power_of_two()
            .max(self.params.lighting_floor_n)
            .clamp(self.params.lighting_min_n, self.params.lighting_max_n)
    }

    /// §4.3: Algorithm 1 coarse to fine from `start` (any level).
    pub fn solve_lighting(
        &self,
        ck: &Checkpoint,
        start: &CubeMap,
        diffuse_from: Option<&CubeMap>,
        iteration: usize,
    ) -> crate::Result<(CubeMap, Vec<lighting::LevelStats>)> {
        let tr = self.traces;
        let weights = Self::lighting_weights(ck);
        let mut order: Vec<usize> = (0..ck.points.len()).filter(|&p| weights[p] > 0.0).collect();
        order.sort_by(|&a, &b| weights[b].total_cmp(&weights[a]).then(a.cmp(&b)));
        order.truncate(self.params.lighting_points);
        if order.is_empty() {
            return Ok((start.clone(), Vec::new()));
        }
        let shadow = iteration > 0;
        let materials: Vec<Microfacet> = order
            .iter()
            .map(|&p| Self::material(&ck.points[p], shadow))
            .collect();
        let prev = diffuse_from.map(|d| Lighting::new(d.resampled(d.n.next_power_of_two().max(1))));
        let total_obs: usize = order.iter().map(|&p| tr.count_valid(p)).sum();
        let stride = total_obs.div_ceil(self.params.lighting_rows).max(1);
        let wmax = order.iter().map(|&p| weights[p]).fold(0.0f32, f32::max);
        let mut obs = Vec::new();
        for (m, &p) in order.iter().enumerate() {
            let rho_d = Vec3::from_array(ck.points[p].rho_d);
            for (f, i) in thinned_observations(tr, p, m, stride) {
                let n = tr.normal_world(p, f);
                let v = tr.view_world(p, f);
                let diffuse = match &prev {
                    Some(prev) => rho_d * prev.irradiance(n) / std::f32::consts::PI,
                    None => Vec3::ZERO,
                };
                obs.push(lighting::LightingObservation {
                    normal_world: n,
                    view_world: v,
                    specular_observed: (tr.radiance[i] - diffuse).max(Vec3::ZERO),
                    observed: tr.radiance[i],
                    weight: weights[p] / wmax,
                    material: m as u32,
                });
            }
        }
        let finest = self.lighting_finest_n(ck);
        let mut n = self.params.lighting_min_n.min(finest);
        if self.params.lighting_warm_start && iteration > 1 {
            let previous = ck
                .history
                .last()
                .and_then(|h| h.lighting_levels.last())
                .map(|l| l.n);
            if let Some(prev) = previous {
                n = prev.clamp(n, finest);
            }
        }
        let mut env = start.resampled(n);
        let mut stats = Vec::new();
        let sigma = 0.5
            * percentile(materials.iter().map(|m| m.ndf.lambda_rad).collect(), 0.5)
                .max(std::f32::consts::FRAC_PI_2 / n as f32);
        let mut previous_entries: Option<usize> = None;
        loop {
            self.progress.stage(&format!("lighting {n}x{n}"), 1);
            // Kernels grow about 4 times per level; thin the rows where this level's
            // would pass the memory cap.
            let cap = self.params.lighting_max_kernel_entries.max(1);
            let row_stride = match previous_entries {
                Some(e) if 4 * e > cap => (4 * e).div_ceil(cap),
                _ => 1,
            };
            let level_obs: Vec<lighting::LightingObservation> = if row_stride > 1 {
                obs.iter().step_by(row_stride).cloned().collect()
            } else {
                obs.clone()
            };
            let mut problem = lighting::LightingProblem::new(n, level_obs, &materials);
            previous_entries = Some(problem.entries() * row_stride);
            if self.params.walk.presolve_diffuse
                && self.params.walk.presolve_method == lighting::Presolve::IrlsCg
            {
                problem = problem.with_diffuse(&materials, self.params.walk.presolve_diffuse_n);
            }
            let seed = self.params.seed ^ ((iteration as u64) << 32) ^ n as u64;
            let tl = Instant::now();
            let (solved, st) = problem.solve(&env, &self.params.walk, sigma, seed);
            self.progress.advance(1);
            self.progress.message(&format!(
                "  lighting level {n}: {} rows, {} kernel entries, {} outer iterations, objective {:.4} -> {:.4}, {:.1}s",
                st.rows, st.kernel_entries, st.outer_iterations, st.objective_before, st.objective_after, tl.elapsed().as_secs_f64()
            ));
            if row_stride > 1 {
                self.progress.message(&format!(
                    "  lighting level {n}: rows thinned 1 in {row_stride} to keep the kernel under lighting_max_kernel_entries = {cap}"
                ));
            }
            stats.push(st);
            env = solved;
            if n >= finest {
                break;
            }
            n *= 2;
            env = env.upsample();
        }
        // Stored bilinearly upsampled: the kernels above integrate the bilinear
        // interpolation of the solved texels, and so does every later evaluation.
        let store = self.params.lighting_store_n.max(env.n);
        Ok((env.resampled(store), stats))
    }

    /// The checkpoint's lighting plus the [`low_frequency`] correction fitted to every seen
    /// point's observations (frames evenly thinned to `low_frequency_rows` in all).
    pub fn correct_low_frequency(
        &self,
        ck: &Checkpoint,
    ) -> (CubeMap, low_frequency::CorrectionStats) {
        let tr = self.traces;
        let map = Self::lighting_map(ck);
        let f0 = fresnel_dielectric(1.0, FRESNEL_IOR);
        let shadow = ck.iteration > 0 || !ck.history.is_empty();
        let seen: Vec<usize> = (0..ck.points.len())
            .filter(|&p| ck.points[p].seen)
            .collect();
        let total: usize = seen.iter().map(|&p| tr.count_valid(p)).sum();
        let stride = total.div_ceil(self.params.low_frequency_rows.max(1)).max(1);
        low_frequency::correct(&map, 3, |env, basis| {
            seen.par_iter()
                .enumerate()
                .flat_map_iter(|(m, &p)| {
                    let mat = Self::material(&ck.points[p], shadow);
                    // The diffuse share of the point's reflected energy (the complement of
                    // eq. 16's w_s): the lighting solve already fits what the specular
                    // points see.
                    let sp = luminance(mat.rho_s) * f0;
                    let d = luminance(mat.rho_d);
                    let weight = if sp + d > 0.0 { d / (sp + d) } else { 0.0 };
                    let mut out = Vec::new();
                    if weight < 0.05 {
                        return out;
                    }
                    for (f, i) in thinned_observations(tr, p, m, stride) {
                        let (n, v) = (tr.normal_world(p, f), tr.view_world(p, f));
                        out.push(low_frequency::CorrectionRow {
                            response: basis.response(&mat, n, v),
                            residual: tr.radiance[i] - Prefiltered::eval_one(env, &mat, n, v),
                            weight,
                        });
                    }
                    out
                })
                .collect()
        })
    }

    /// Eq. 5 as mean squared residual over mean squared observation, on an evenly spaced
    /// subset of at most 1,500 valid points.
    pub fn objective(&self, ck: &Checkpoint) -> f64 {
        let env = Lighting::new(Self::lighting_map(ck));
        let valid: Vec<usize> = (0..ck.points.len())
            .filter(|&p| ck.points[p].seen)
            .collect();
        let stride = valid.len().div_ceil(1500).max(1);
        let sums: Vec<(f64, f64)> = valid
            .par_iter()
            .step_by(stride)
            .map(|&p| {
                self.point_residual(&env, p, &Self::material(&ck.points[p], ck.iteration > 0))
            })
            .collect();
        let (r2, i2) = sums.iter().fold((0.0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
        if i2 > 0.0 {
            r2 / i2
        } else {
            0.0
        }
    }

    /// Point `p`'s squared RGB residual and squared observation, summed over its valid
    /// frames, with material `m` under `env` (one point's share of eq. 5).
    fn point_residual(&self, env: &Lighting, p: usize, m: &Microfacet) -> (f64, f64) {
        self.point_predictions(env, p, m).fold(
            (0.0f64, 0.0f64),
            |(r2, i2), (_, observed, model)| {
                (
                    r2 + (observed - model).length_squared() as f64,
                    i2 + observed.length_squared() as f64,
                )
            },
        )
    }

    /// The forward model against point `p`'s trace: `(frame, observed, model)` for every
    /// valid frame, the model being eq. 3 for material `m` under `env`.
    pub(crate) fn point_predictions<'s>(
        &'s self,
        env: &'s Lighting,
        p: usize,
        m: &'s Microfacet,
    ) -> impl Iterator<Item = (usize, Vec3, Vec3)> + 's {
        let tr = self.traces;
        (0..tr.n_frames()).filter_map(move |f| {
            let i = tr.index(p, f);
            tr.valid[i].then(|| {
                let model =
                    Prefiltered::eval_one(env, m, tr.normal_world(p, f), tr.view_world(p, f));
                (f, tr.radiance[i], model)
            })
        })
    }

    /// §4.1's enhanced lighting `E_s`: the current lighting's luminance (at most
    /// `max_n` texels per edge) blurred and shock-filtered; and the filter's steps.
    fn enhanced_lighting(&self, ck: &Checkpoint, max_n: usize) -> (CubeMap, usize) {
        let env = Self::lighting_map(ck);
        let ng = env.n.min(max_n);
        let lum = edges::luminance_map(&env.resampled(ng));
        edges::enhance(
            &lum,
            self.params.blur_sr,
            self.params.shock_tol,
            self.params.shock_max_steps,
            self.params.shock_stop,
        )
    }

    /// What the refinement's lobes integrate: `None` (the current lighting) unless
    /// `refine_sharpened`, else `E_s` at `refine_max_n` texels per edge (`enhanced`, the
    /// one §4.1 used, where that is its level).
    pub fn refinement_lighting(&self, ck: &Checkpoint, enhanced: &CubeMap) -> Option<CubeMap> {
        if !self.params.refine_sharpened {
            return None;
        }
        let n = Self::lighting_map(ck).n.min(self.params.refine_max_n);
        Some(if n == enhanced.n {
            enhanced.clone()
        } else {
            self.enhanced_lighting(ck, n).0
        })
    }

    /// §4.1 for every point: edges of the current lighting, then the NNLS solves. Returns
    /// the edge map and the enhanced (blurred, shock-filtered) luminance `E_s`.
    pub fn ndf_stage(&self, ck: &mut Checkpoint, stats: &mut IterationStats) -> (CubeMap, CubeMap) {
        let tr = self.traces;
        let nf = tr.n_frames();
        let (enhanced, steps) = self.enhanced_lighting(ck, self.params.edge_max_n);
        let ng = enhanced.n;
        stats.shock_steps = steps;
        let geo = CubeGeometry::new(ng);
        let index = CubeMap::new(edges::EDGE_INDEX_N);
        let index_geo = CubeGeometry::new(edges::EDGE_INDEX_N);
        // Footprint buckets: lambda rounded to half-octaves.
        let bucket_of = |lambda: f32| -> i32 { (lambda.max(1e-3).log2() * 2.0).round() as i32 };
        let mut buckets: Vec<i32> = ck
            .points
            .iter()
            .filter(|p| p.seen)
            .map(|p| bucket_of(p.lambda_rad))
            .collect();
        buckets.sort_unstable();
        buckets.dedup();
        let grads: Vec<Vec<f32>> = self
            .delta
            .rotations
            .iter()
            .map(|rd| edges::temporal_gradient(&enhanced, &geo, *rd))
            .collect();
        let mut edge_sets = Vec::new();
        let mut edge_vis = vec![0.0f32; geo.len()];
        let mut edge_texels = 0;
        for &b in &buckets {
            let radius = 2f32.powf(b as f32 / 2.0).min(std::f32::consts::FRAC_PI_2);
            // Coherence on a level where the footprint spans a few texels at most ~16.
            let nr = ((8.0 / radius).ceil() as usize)
                .next_power_of_two()
                .clamp(8, ng);
            let rgeo = CubeGeometry::new(nr);
            let rs: Vec<Vec<f32>> = if nr == ng {
                grads
                    .iter()
                    .map(|g| edges::coherence(g, &geo, radius))
                    .collect()
            } else {
                let coarse = enhanced.resampled(nr);
                self.delta
                    .rotations
                    .iter()
                    .map(|rd| {
                        let g = edges::temporal_gradient(&coarse, &rgeo, *rd);
                        let r = edges::coherence(&g, &rgeo, radius);
                        let rmap = CubeMap {
                            n: nr,
                            data: r.iter().map(|v| Vec3::splat(*v)).collect(),
                        };
                        geo.direction
                            .iter()
                            .map(|d| rmap.lookup_nearest(*d).x)
                            .collect()
                    })
                    .collect()
            };
            let rmax = rs.iter().flatten().cloned().fold(0.0f32, f32::max);
            let tau = ck.tau_r_fraction * rmax;
            let mut mask = vec![false; geo.len()];
            for (r, g) in rs.iter().zip(&grads) {
                for k in 0..geo.len() {
                    if r[k] > tau && g[k] != 0.0 {
                        mask[k] = true;
                        edge_vis[k] = edge_vis[k].max(g[k].abs());
                    }
                }
            }
            let set = edges::EdgeSet::from_mask(&mask, &geo, &index);
            edge_texels += set.len();
            edge_sets.push((b, set));
        }
        stats.edge_texels = edge_texels;
        self.progress.stage("NDF (eq. 10)", ck.points.len() as u64);
        let shadow_prev = true;
        let fits: Vec<Option<ndf_fit::NdfFit>> = ck
            .points
            .par_iter()
            .enumerate()
            .map(|(p, ps)| {
                self.progress.advance(1);
                if !ps.seen {
                    return None;
                }
                let b = bucket_of(ps.lambda_rad);
                let set = &edge_sets.iter().find(|(bb, _)| *bb == b)?.1;
                let mut pairs = Vec::new();
                let n_pairs = (0..nf.saturating_sub(1))
                    .filter(|&f| tr.valid[tr.index(p, f)] && tr.valid[tr.index(p, f + 1)])
                    .count();
                let stride = n_pairs.div_ceil(self.params.ndf_pairs.max(1)).max(1);
                let mut k = 0usize;
                for f in 0..nf.saturating_sub(1) {
                    let (i0, i1) = (tr.index(p, f), tr.index(p, f + 1));
                    if !(tr.valid[i0] && tr.valid[i1]) {
                        continue;
                    }
                    k += 1;
                    if !(k + p).is_multiple_of(stride) {
                        continue;
                    }
                    pairs.push(ndf_fit::PairObservation {
                        normal_world: tr.normal_world(p, f),
                        view_world: tr.view_world(p, f),
                        next_mirror_world: mirror(
                            tr.normal_world(p, f + 1),
                            tr.view_world(p, f + 1),
                        ),
                        gradient: init::lum(tr.radiance[i1]) - init::lum(tr.radiance[i0]),
                    });
                }
                let shadow = if shadow_prev {
                    ShadowTable::from_ndf(&ps.ndf())
                } else {
                    ShadowTable::none()
                };
                ndf_fit::fit_point(
                    &pairs,
                    &enhanced,
                    set,
                    &geo,
                    &index_geo,
                    ps.lambda_rad,
                    &shadow,
                )
            })
            .collect();
        let mut with_edges = 0;
        for (ps, fit) in ck.points.iter_mut().zip(fits) {
            match fit {
                Some(fit) => {
                    with_edges += 1;
                    ps.crossed_edge = true;
                    ps.edge_strength = fit.edge_strength;
                    if let Some(ndf) = fit.ndf {
                        ps.ndf = ndf.samples;
                    }
                }
                None => ps.edge_strength = 0.0,
            }
        }
        stats.points_with_edges = with_edges;
        let edge_map = CubeMap {
            n: ng,
            data: edge_vis.iter().map(|v| Vec3::splat(*v)).collect(),
        };
        (edge_map, enhanced)
    }

    /// [`refine`] for every point that has an NDF: NDF and diffuse albedo jointly under
    /// the current lighting.
    /// `specular_lighting` is what the lobes integrate (the enhanced `E_s` of §4.1 where
    /// [`Params::refine_sharpened`] is set); the diffuse term uses the current lighting.
    pub fn refine_stage(&self, ck: &mut Checkpoint, specular_lighting: Option<&CubeMap>) {
        self.refine_stage_only(ck, specular_lighting, None, self.params.refine_observations)
    }

    /// [`Solver::refine_stage`] for the points `only` marks (all where `None`), each on at
    /// most `observations_cap` of its own observations (at least 8; evenly thinned) and
    /// `observations_cap / refine_pool_neighbours` of each neighbour's it pools with.
    fn refine_stage_only(
        &self,
        ck: &mut Checkpoint,
        specular_lighting: Option<&CubeMap>,
        only: Option<&[bool]>,
        observations_cap: usize,
    ) {
        let out = self.refine_fits(ck, specular_lighting, only, observations_cap, 0.0);
        for (ps, r) in ck.points.iter_mut().zip(out) {
            if let Some(ndf) = r.and_then(|r| r.ndf) {
                ps.ndf = ndf.samples;
            }
        }
    }

    /// The refinement's fits ([`refine::refine_point_pooled`]) of the points `only` marks
    /// (all where `None`) that have a lobe, without applying them; `parametric_tolerance`
    /// as there (infinite: the best analytic lobe wherever one is found).
    fn refine_fits(
        &self,
        ck: &Checkpoint,
        specular_lighting: Option<&CubeMap>,
        only: Option<&[bool]>,
        observations_cap: usize,
        parametric_tolerance: f32,
    ) -> Vec<Option<refine::Refined>> {
        let tr = self.traces;
        let env_map = Self::lighting_map(ck);
        let env = Lighting::new(env_map.clone());
        let light = refine::RefineLighting::new(specular_lighting.unwrap_or(&env_map));
        self.progress
            .stage("NDF refinement", ck.points.len() as u64);
        let cap = observations_cap.max(8);
        let observations = |p: usize, cap: usize| -> Vec<refine::RefineObservation> {
            let frames: Vec<usize> = (0..tr.n_frames())
                .filter(|&f| tr.valid[tr.index(p, f)])
                .collect();
            let stride = frames.len().div_ceil(cap).max(1);
            frames
                .iter()
                .step_by(stride)
                .map(|&f| {
                    let n = tr.normal_world(p, f);
                    refine::RefineObservation {
                        normal_world: n,
                        view_world: tr.view_world(p, f),
                        observed: init::lum(tr.radiance[tr.index(p, f)]),
                        diffuse_trace: luminance(env.irradiance(n)) / std::f32::consts::PI,
                    }
                })
                .collect()
        };
        let pooling = self.params.refine_pooling;
        let k = self.params.refine_pool_neighbours;
        let pool = pooling > 0.0 && k > 0;
        let (nbrs, profiles): (&[Vec<u32>], Vec<[f32; 24]>) = if pool {
            let profiles = ck
                .points
                .iter()
                .map(|ps| refine::lobe_profile(&ps.ndf(), luminance(Vec3::from_array(ps.rho_s))))
                .collect();
            (self.neighbours(), profiles)
        } else {
            (&[], Vec::new())
        };
        let pool_cap = (cap / k.max(1)).max(8);
        let points = &ck.points;
        points
            .par_iter()
            .enumerate()
            .map(|(p, ps)| {
                self.progress.advance(1);
                if !(ps.seen && ps.crossed_edge) || only.is_some_and(|m| !m[p]) {
                    return None;
                }
                let obs = observations(p, cap);
                let mut pooled = Vec::new();
                for &q in nbrs.get(p).into_iter().flatten().take(k) {
                    let q = q as usize;
                    let nq = &points[q];
                    if !(nq.seen && nq.crossed_edge) {
                        continue;
                    }
                    let w = refine::lobe_similarity(
                        &profiles[p],
                        &profiles[q],
                        self.params.refine_pool_similarity,
                    );
                    if w < 0.05 {
                        continue;
                    }
                    let oq = observations(q, pool_cap);
                    let rd = luminance(Vec3::from_array(nq.rho_d));
                    let weight = pooling * w * obs.len() as f32 / (oq.len().max(1) * k) as f32;
                    pooled.extend(oq.iter().map(|o| refine::PooledObservation {
                        normal_world: o.normal_world,
                        view_world: o.view_world,
                        specular_observed: o.observed - rd * o.diffuse_trace,
                        weight,
                    }));
                }
                let ndf = ps.ndf();
                let shadow = ShadowTable::from_ndf(&ndf);
                // Resolve the core of the current estimate.
                let core = ndf.half_max_rad();
                refine::refine_point_pooled(
                    &obs,
                    &pooled,
                    &light,
                    ps.lambda_rad,
                    core,
                    &shadow,
                    self.params.refine_smoothness,
                    parametric_tolerance,
                )
            })
            .collect()
    }

    /// Whether the albedo stage evaluates the lobes with shadowing: from the previous
    /// iteration's NDF, so not in the first (§4.4: `G = 1`).
    fn albedo_shadowing(ck: &Checkpoint) -> bool {
        ck.iteration > 0 || !ck.history.is_empty()
    }

    /// §4.2 for every point. Returns each fitted point's squared RGB residual and squared
    /// observation under the current lighting (its share of eq. 5, over all valid frames),
    /// from the traces the fit evaluated, for the monotone guard.
    pub fn albedo_stage(&self, ck: &mut Checkpoint) -> Vec<Option<(f64, f64)>> {
        self.albedo_stage_only(ck, None, 0, None).0
    }

    /// [`Solver::albedo_stage`] for the points `only` marks (all where `None`), on at most
    /// `cap` of each point's valid frames, evenly thinned (all where 0); the residuals are
    /// over those frames. With [`Params::specular_min_gain_global`] the object-wide choice
    /// of keeping the specular term is made over these points, or is `specular` where
    /// given; it is returned with the residuals (`true` without the object-wide selection).
    fn albedo_stage_only(
        &self,
        ck: &mut Checkpoint,
        only: Option<&[bool]>,
        cap: usize,
        specular: Option<bool>,
    ) -> (Vec<Option<(f64, f64)>>, bool) {
        let tr = self.traces;
        let env = Lighting::new(Self::lighting_map(ck));
        self.progress
            .stage("albedo (eq. 15)", ck.points.len() as u64);
        let irls = self.params.albedo_irls;
        let shadow = Self::albedo_shadowing(ck);
        let priors = self.split_priors(ck);
        let global = self.params.specular_min_gain_global;
        let min_cos_view = self.params.diffuse_only_min_cos_view;
        let fitted: Vec<Option<PointAlbedoFit>> = ck
            .points
            .par_iter()
            .enumerate()
            .map(|(p, ps)| {
                self.progress.advance(1);
                if !ps.seen || only.is_some_and(|m| !m[p]) {
                    return None;
                }
                let m = Self::material(ps, shadow);
                // Frames seen from behind the surface (never valid in practice) predict 0,
                // as `Prefiltered::eval_one` does.
                let mut cos_view = Vec::new();
                let obs: Vec<albedo::AlbedoObservation> = tr
                    .thinned_valid_frames(p, cap)
                    .into_iter()
                    .map(|f| {
                        let n = tr.normal_world(p, f);
                        let v = tr.view_world(p, f);
                        cos_view.push(n.dot(v));
                        albedo::AlbedoObservation {
                            observed: tr.radiance[tr.index(p, f)],
                            diffuse_trace: env.irradiance(n) / std::f32::consts::PI,
                            specular_trace: Prefiltered::specular_one(&env, &m, n, v),
                        }
                    })
                    .collect();
                let fit = if global > 0.0 {
                    AlbedoChoice::Both(albedo::fit_albedo_candidates(&obs, irls, priors[p]))
                } else {
                    let (d, s, _, _) = albedo::fit_albedo_selected(
                        &obs,
                        irls,
                        self.params.specular_min_gain,
                        priors[p],
                    );
                    AlbedoChoice::Chosen(d, s)
                };
                Some((obs, cos_view, fit))
            })
            .collect();
        // The object-wide model selection: one decision for every point fitted.
        let specular = match specular {
            _ if global <= 0.0 => true,
            Some(given) => given,
            None => {
                let (mut with, mut without) = (0.0f64, 0.0f64);
                let mut gains = Vec::new();
                for (_, _, fit) in fitted.iter().flatten() {
                    if let AlbedoChoice::Both(c) = fit {
                        with += c.squared_residual;
                        without += c.diffuse_only_squared_residual;
                        if c.diffuse_only_squared_residual > 0.0 {
                            gains.push(
                                1.0 - (c.squared_residual / c.diffuse_only_squared_residual).sqrt()
                                    as f32,
                            );
                        }
                    }
                }
                if without > 0.0 {
                    self.progress.message(&format!(
                        "  albedo: the specular term lowers the RMS residual by {:.1}% (median point {:.1}%; needed {:.0}%)",
                        100.0 * (1.0 - (with / without).sqrt()),
                        100.0 * percentile(gains, 0.5),
                        100.0 * global
                    ));
                }
                albedo::specular_earns_its_place(with, without, global)
            }
        };
        let out: Vec<Option<FittedAlbedo>> = fitted
            .into_par_iter()
            .map(|f| {
                let (obs, cos_view, fit) = f?;
                let (d, s) = match fit {
                    AlbedoChoice::Chosen(d, s) => (d, s),
                    AlbedoChoice::Both(_) if !specular && min_cos_view > 0.0 => {
                        let (d, _) = albedo::fit_diffuse_only(&obs, &cos_view, min_cos_view, irls);
                        (d, Vec3::ZERO)
                    }
                    AlbedoChoice::Both(c) => {
                        let (d, s, _) = c.choose(specular);
                        (d, s)
                    }
                };
                let (mut r2, mut i2) = (0.0f64, 0.0f64);
                for (o, &cos) in obs.iter().zip(&cos_view) {
                    let l = if cos > 0.0 {
                        d * o.diffuse_trace + s * o.specular_trace
                    } else {
                        Vec3::ZERO
                    };
                    r2 += (o.observed - l).length_squared() as f64;
                    i2 += o.observed.length_squared() as f64;
                }
                Some((d, s, (r2, i2)))
            })
            .collect();
        let mut residuals = Vec::with_capacity(out.len());
        for (ps, o) in ck.points.iter_mut().zip(out) {
            if let Some((d, s, r2)) = o {
                ps.rho_d = d.to_array();
                ps.rho_s = s.to_array();
                residuals.push(Some(r2));
            } else {
                residuals.push(None);
            }
        }
        (residuals, specular)
    }

    /// Each point's [`albedo::SplitPrior`] from the current materials: per channel the
    /// median specular fraction over the point and its neighbours that have an albedo.
    fn split_priors(&self, ck: &Checkpoint) -> Vec<Option<albedo::SplitPrior>> {
        let strength = self.params.albedo_split_prior;
        let k = self.params.albedo_split_neighbours;
        if strength <= 0.0 {
            return vec![None; ck.points.len()];
        }
        let nbrs = self.neighbours();
        let fraction = |ps: &PointState, c: usize| -> Option<f32> {
            let (d, s) = (ps.rho_d[c], ps.rho_s[c]);
            (ps.seen && d + s > 0.0 && (d + s).is_finite()).then(|| s / (d + s))
        };
        ck.points
            .par_iter()
            .enumerate()
            .map(|(p, ps)| {
                let mut f = Vec3::ZERO;
                for c in 0..3 {
                    let mut v: Vec<f32> = std::iter::once(ps)
                        .chain(nbrs[p].iter().take(k).map(|&q| &ck.points[q as usize]))
                        .filter_map(|q| fraction(q, c))
                        .collect();
                    if v.is_empty() {
                        return None;
                    }
                    v.sort_by(|a, b| a.total_cmp(b));
                    f[c] = v[v.len() / 2];
                }
                Some(albedo::SplitPrior {
                    specular_fraction: f,
                    strength,
                })
            })
            .collect()
    }

    /// Restores each point's material from `before` where it fitted the point's trace
    /// better than the new one under the current lighting (squared RGB residual over all
    /// valid frames, shadowing from each NDF). Returns how many points were restored.
    pub fn keep_better_points(&self, ck: &mut Checkpoint, before: &[PointState]) -> usize {
        self.keep_better_points_given(ck, before, None)
    }

    /// [`Solver::keep_better_points`] with the new materials' residuals already known
    /// (what [`Solver::albedo_stage`] returns), so only the previous materials' traces are
    /// evaluated; they serve only where that stage used shadowing too.
    fn keep_better_points_given(
        &self,
        ck: &mut Checkpoint,
        before: &[PointState],
        new_residual: Option<&[Option<(f64, f64)>]>,
    ) -> usize {
        let env = Lighting::new(Self::lighting_map(ck));
        // Shadowing from each NDF; the albedo stage's residuals serve only where it used it.
        let new_residual = new_residual.filter(|_| Self::albedo_shadowing(ck));
        let residual =
            |p: usize, ps: &PointState| self.point_residual(&env, p, &Self::material(ps, true)).0;
        let keep: Vec<bool> = ck
            .points
            .par_iter()
            .zip(before.par_iter())
            .enumerate()
            .map(|(p, (new, old))| {
                if !(new.seen
                    && old.seen
                    && old.crossed_edge
                    && (new.ndf != old.ndf || new.rho_d != old.rho_d || new.rho_s != old.rho_s))
                {
                    return false;
                }
                let r_new = match new_residual.and_then(|r| r[p]) {
                    Some(r) => r.0,
                    None => residual(p, new),
                };
                residual(p, old) < r_new
            })
            .collect();
        let mut kept = 0;
        for ((ps, old), k) in ck.points.iter_mut().zip(before).zip(keep) {
            if k {
                ps.ndf = old.ndf;
                ps.lambda_rad = old.lambda_rad;
                ps.rho_d = old.rho_d;
                ps.rho_s = old.rho_s;
                kept += 1;
            }
        }
        kept
    }

    /// One NDF / albedo / lighting iteration; returns the edge map it detected.
    pub fn iterate(&self, ck: &mut Checkpoint) -> crate::Result<CubeMap> {
        let it = ck.iteration + 1;
        let mut stats = IterationStats {
            iteration: it,
            tau_r_fraction: ck.tau_r_fraction,
            ..Default::default()
        };
        let t = Instant::now();
        let before = self.params.monotone_materials.then(|| ck.points.clone());
        let (edges, enhanced) = self.ndf_stage(ck, &mut stats);
        if self.params.refine {
            let tr = Instant::now();
            let sharp = self.refinement_lighting(ck, &enhanced);
            self.refine_stage(ck, sharp.as_ref());
            self.progress.message(&format!(
                "  NDF: eq. 10 {:.1}s, refinement {:.1}s",
                tr.duration_since(t).as_secs_f64(),
                tr.elapsed().as_secs_f64()
            ));
        }
        stats.seconds_ndf = t.elapsed().as_secs_f64();
        let t = Instant::now();
        // With the selection deferred to the last iteration, the alternation keeps the term.
        let given = self.selection_deferred().then_some(true);
        let (residuals, specular) = self.albedo_stage_only(ck, None, 0, given);
        // Where the object-wide selection dropped the specular term, the previous
        // materials (with lobes) are not candidates: the simpler model is chosen even
        // though it fits a little worse.
        if let Some(before) = before.filter(|_| specular) {
            stats.points_kept = self.keep_better_points_given(ck, &before, Some(&residuals));
        }
        if self.params.specular_min_gain_global > 0.0 && given.is_none() {
            stats.specular_kept = Some(specular);
            self.progress.message(&format!(
                "  albedo: object-wide selection {} the specular term",
                if specular { "kept" } else { "dropped" }
            ));
        }
        let given_lighting = self.params.lighting_given;
        if !specular && self.params.diffuse_only_lighting_n > 0 && !given_lighting {
            stats.diffuse_only_lighting = self.fit_diffuse_only_lighting(ck);
        }
        stats.seconds_albedo = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut levels = Vec::new();
        if !given_lighting {
            let start = Self::lighting_map(ck);
            let solved = self.solve_lighting(ck, &start, Some(&start), it)?;
            levels = solved.1;
            self.set_lighting(ck, solved.0);
        }
        if self.params.low_frequency_lighting && !given_lighting {
            let (env, lf) = self.correct_low_frequency(ck);
            self.progress.message(&format!(
                "  low-frequency lighting correction: {} rows, RMS residual {:.4} -> {:.4}",
                lf.rows, lf.rms_before, lf.rms_after
            ));
            self.set_lighting(ck, env);
        }
        stats.seconds_lighting = t.elapsed().as_secs_f64();
        stats.lighting_levels = levels;
        ck.iteration = it;
        ck.tau_r_fraction *= self.params.tau_r_decay;
        ck.seconds.ndf += stats.seconds_ndf;
        ck.seconds.albedo += stats.seconds_albedo;
        ck.seconds.lighting += stats.seconds_lighting;
        stats.objective = self.objective(ck);
        let prev = ck
            .history
            .last()
            .map(|h| h.objective)
            .unwrap_or(f64::INFINITY);
        stats.relative_change = if prev.is_finite() && prev > 0.0 {
            (prev - stats.objective).abs() / prev
        } else {
            1.0
        };
        let valid: Vec<&PointState> = ck
            .points
            .iter()
            .filter(|p| p.seen && p.crossed_edge)
            .collect();
        let lambdas: Vec<f32> = valid.iter().map(|p| p.lambda_rad).collect();
        stats.lambda_rad = [
            percentile(lambdas.clone(), 0.0),
            percentile(lambdas.clone(), 0.5),
            percentile(lambdas, 1.0),
        ];
        let e95: Vec<f32> = valid
            .iter()
            .map(|p| p.ndf().energy_angle_rad(0.95))
            .collect();
        stats.ndf_energy_angle_rad = [
            percentile(e95.clone(), 0.1),
            percentile(e95.clone(), 0.5),
            percentile(e95, 0.9),
        ];
        if it >= 2
            && self
                .params
                .converged_after(&ck.history, stats.relative_change)
        {
            ck.converged = true;
        }
        if given.is_some() && (ck.converged || it >= self.params.iterations) {
            let t = Instant::now();
            self.select_model(ck, &mut stats);
            stats.seconds_albedo += t.elapsed().as_secs_f64();
            ck.seconds.albedo += t.elapsed().as_secs_f64();
        }
        self.progress.message(&format!(
            "iteration {it}: objective {:.5} (change {:.2}%), {} points crossed {} edge texels, {} kept their material, NDF {:.1}s albedo {:.1}s lighting {:.1}s",
            stats.objective,
            100.0 * stats.relative_change,
            stats.points_with_edges,
            stats.edge_texels,
            stats.points_kept,
            stats.seconds_ndf,
            stats.seconds_albedo,
            stats.seconds_lighting
        ));
        ck.history.push(stats);
        ck.edges_n = edges.n;
        ck.edges = edges.data.iter().map(|v| v.to_array()).collect();
        Ok(edges)
    }

    /// The material maps of a checkpoint as it stands.
    pub fn maps_of(&self, ck: &Checkpoint) -> MaterialMaps {
        let tr = self.traces;
        let layout = tr.points.layout;
        let mut maps = MaterialMaps::new(layout);
        let weights = Self::lighting_weights(ck);
        let wmax = weights.iter().cloned().fold(0.0f32, f32::max).max(1e-12);
        // The analytic fits are 1-D searches per point: in parallel.
        let roughness: Vec<[f32; 2]> = ck
            .points
            .par_iter()
            .map(|ps| {
                let ndf = ps.ndf();
                [ndf.fit_ggx_alpha(), ndf.fit_beckmann_m()]
            })
            .collect();
        for (p, ps) in ck.points.iter().enumerate() {
            let t = tr.points.map_index[p] as usize;
            maps.diffuse_albedo[t] = ps.rho_d;
            maps.specular_albedo[t] = ps.rho_s;
            maps.ndf[t] = ps.ndf;
            maps.ndf_lambda_rad[t] = ps.lambda_rad;
            maps.roughness[t] = roughness[p];
            maps.valid[t] = ps.seen && ps.crossed_edge;
            maps.confidence[t] = weights[p] / wmax;
        }
        maps
    }

    /// Coarse-to-fine over the points ([`densify`]): every point of this solver's traces
    /// gets its own material under the final lighting of `coarse`, the checkpoint of the
    /// alternation run on the points `subset` of these (see [`densify::solve_subset`]).
    /// Returns the result for all points.
    pub fn densify(&self, coarse: &Checkpoint, subset: &[usize], edges: CubeMap) -> Reconstruction {
        let tr = self.traces;
        let t = Instant::now();
        let near = densify::nearest_coarse(&tr.points.subset(subset), &tr.points);
        let mut ck = Checkpoint {
            points: Vec::new(),
            ..coarse.clone()
        };
        ck.points = (0..tr.n_points())
            .into_par_iter()
            .map(|p| {
                let mut s = coarse.points[near[p]].clone();
                s.seen = tr.count_valid(p) >= self.params.min_observations;
                s
            })
            .collect();
        // 1. The neighbour's lobe with the point's own albedos.
        let cap = self.params.densify_observations;
        let decided = Self::specular_decision(coarse);
        let (r_start, specular) = self.albedo_stage_only(&mut ck, None, cap, decided);
        let mut albedo_s = t.elapsed().as_secs_f64();
        // 2. Where that explains the trace clearly worse than it explains the solved
        //    point's own, the point's own lobe, then its albedos again (not where the
        //    object-wide selection dropped the lobes).
        let relative = |r: Option<(f64, f64)>| r.map(|(r2, i2)| r2 / i2.max(1e-30));
        let ratio = self.params.densify_refine_ratio as f64;
        let refine: Vec<bool> = (0..tr.n_points())
            .map(|p| {
                let own = relative(r_start[p]);
                let solved = relative(r_start[subset[near[p]]]);
                self.params.refine
                    && specular
                    && matches!((own, solved), (Some(o), Some(s)) if o > ratio * s)
            })
            .collect();
        let refined = refine.iter().filter(|r| **r).count();
        let (mut ndf_s, mut kept) = (0.0, 0);
        // `E_s` of the final lighting, made once for the refinements and the analytic
        // lobes below where either needs it.
        let t = Instant::now();
        let sharp = (self.params.refine_sharpened
            && self.params.refine
            && specular
            && (refined > 0 || self.params.analytic_lobes > 0.0))
            .then(|| self.enhanced_lighting(&ck, self.params.refine_max_n).0);
        ndf_s += t.elapsed().as_secs_f64();
        if refined > 0 {
            let start = ck.points.clone();
            let t = Instant::now();
            let refine_cap = match self.params.densify_refine_observations {
                0 => self.params.refine_observations,
                c => c,
            };
            self.refine_stage_only(&mut ck, sharp.as_ref(), Some(&refine), refine_cap);
            ndf_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let (r_new, _) = self.albedo_stage_only(&mut ck, Some(&refine), cap, Some(specular));
            // 3. Whichever fits the point's trace better.
            for (p, ps) in ck.points.iter_mut().enumerate() {
                if let (Some(a), Some(b)) = (r_start[p], r_new[p]) {
                    if refine[p] && a.0 < b.0 {
                        *ps = start[p].clone();
                        kept += 1;
                    }
                }
            }
            albedo_s += t.elapsed().as_secs_f64();
        }
        let t = Instant::now();
        let analytic = self.analytic_lobes(&mut ck, cap, specular, sharp.as_ref());
        ndf_s += analytic.1;
        self.lobe_consensus(&mut ck, cap, specular);
        self.conserve_energy(&mut ck, cap, specular);
        albedo_s += t.elapsed().as_secs_f64() - analytic.1;
        ck.seconds.ndf += ndf_s;
        ck.seconds.albedo += albedo_s;
        self.progress.message(&format!(
            "densified {} solved points to {}: {refined} refined ({kept} of them kept their neighbour's lobe), NDF {ndf_s:.1}s albedo {albedo_s:.1}s",
            subset.len(),
            tr.n_points()
        ));
        self.reconstruction(ck, edges)
    }

    /// Analytic lobes (not in the paper). Every point with a lobe that met an edge gets
    /// the best analytic
    /// lobe for its trace ([`refine::refine_point_pooled`] under the final lighting, the
    /// refinement's observations and pooling, on at most `densify_refine_observations`
    /// frames) and refits its albedos (§4.2, on at most `cap` frames); it keeps that lobe
    /// where the squared residual is at most `1 + analytic_lobes` times that of its own
    /// lobe with its albedos refitted the same way, and otherwise gets its state back as
    /// it came. The monotone table fits whatever its trace carries, a spike or a
    /// staircase included, where a smooth lobe explains it nearly as well. `specular` is
    /// the object-wide decision already made. `sharp` is `E_s` of the checkpoint's lighting
    /// at `refine_max_n` where the caller has made it already (it is made here otherwise,
    /// when `refine_sharpened` asks for it). Returns how many points changed and the
    /// seconds its lobe fits took.
    pub fn analytic_lobes(
        &self,
        ck: &mut Checkpoint,
        cap: usize,
        specular: bool,
        sharp: Option<&CubeMap>,
    ) -> (usize, f64) {
        let tol = self.params.analytic_lobes as f64;
        if tol <= 0.0 || !specular || !self.params.refine {
            return (0, 0.0);
        }
        let t = Instant::now();
        let made;
        let sharp = match sharp {
            Some(s) => Some(s),
            None if self.params.refine_sharpened => {
                made = self.enhanced_lighting(ck, self.params.refine_max_n).0;
                Some(&made)
            }
            None => None,
        };
        let refine_cap = match self.params.densify_refine_observations {
            0 => self.params.refine_observations,
            c => c,
        };
        let has_lobe = |ps: &PointState| ps.seen && ps.rho_s.iter().any(|v| *v > 0.0);
        let only: Vec<bool> = ck.points.iter().map(has_lobe).collect();
        let fits = self.refine_fits(ck, sharp, Some(&only), refine_cap, f32::INFINITY);
        let ndf_s = t.elapsed().as_secs_f64();
        let candidate: Vec<bool> = fits
            .iter()
            .map(|f| f.is_some_and(|f| f.parametric && f.ndf.is_some()))
            .collect();
        if !candidate.iter().any(|c| *c) {
            return (0, ndf_s);
        }
        let lobes: Vec<Option<TabulatedNdf>> = fits
            .iter()
            .map(|f| f.filter(|f| f.parametric).and_then(|f| f.ndf))
            .collect();
        let changed = self.trial_lobes(ck, &candidate, &lobes, cap, tol);
        self.progress.message(&format!(
            "analytic lobes: {changed} of {} points took the analytic lobe fitted to their trace",
            candidate.iter().filter(|c| **c).count()
        ));
        (changed, ndf_s)
    }

    /// Energy conservation where the lighting is given ([`Params::lighting_given`]; not in
    /// the paper). The albedos are then in absolute units, so a point whose normal-incidence
    /// reflectance `rho_d + F(0) rho_s` (luminance) passes 1 is a fit to something its
    /// own material does not reflect (at a material border, the neighbour's highlight
    /// mixed into its pixels), which relights as a glint hundreds of times too bright.
    /// Such a point takes the NDF of its nearest neighbour that conserves energy and
    /// refits its albedos (§4.2, on at most `cap` frames); where that still passes 1, its
    /// specular albedo is scaled down (to zero where its diffuse albedo alone passes 1).
    /// `specular` is the object-wide decision already made (nothing to do without
    /// lobes). The test assumes the given lighting is in the camera's units: where more
    /// than [`ENERGY_MAX_FAILING`] of the seen points fail it, the lighting's scale is
    /// what is wrong, and nothing is changed. Returns how many points it changed.
    pub fn conserve_energy(&self, ck: &mut Checkpoint, cap: usize, specular: bool) -> usize {
        if !self.params.lighting_given || !specular {
            return 0;
        }
        let f0 = fresnel_dielectric(1.0, FRESNEL_IOR);
        let reflectance = |ps: &PointState| {
            luminance(Vec3::from_array(ps.rho_d)) + f0 * luminance(Vec3::from_array(ps.rho_s))
        };
        let bad: Vec<bool> = ck
            .points
            .iter()
            .map(|ps| ps.seen && reflectance(ps) > 1.0)
            .collect();
        let count = bad.iter().filter(|b| **b).count();
        if count == 0 {
            return 0;
        }
        let seen = ck.points.iter().filter(|ps| ps.seen).count();
        if count as f64 > ENERGY_MAX_FAILING * seen as f64 {
            // The albedos scale with the inverse of the lighting: the factor that brings
            // all but ENERGY_MAX_FAILING of the points to at most 1.
            let reflectances: Vec<f32> = ck
                .points
                .iter()
                .filter(|ps| ps.seen)
                .map(reflectance)
                .collect();
            let factor = percentile(reflectances, 1.0 - ENERGY_MAX_FAILING as f32);
            self.progress.message(&format!(
                "energy conservation: {count} of {seen} points reflect more than they receive: the given lighting is not in the camera's units (scaled by at least {factor:.3} it would let {:.0}% of the points conserve energy); nothing changed",
                100.0 * (1.0 - ENERGY_MAX_FAILING)
            ));
            return 0;
        }
        let nbrs = self.neighbours();
        let before = ck.points.clone();
        for p in (0..ck.points.len()).filter(|&p| bad[p]) {
            let donor = nbrs
                .get(p)
                .into_iter()
                .flatten()
                .map(|&q| q as usize)
                .find(|&q| {
                    let s = &before[q];
                    !bad[q] && s.seen && s.rho_s.iter().any(|v| *v > 0.0)
                });
            if let Some(q) = donor {
                ck.points[p].ndf = before[q].ndf;
                ck.points[p].lambda_rad = before[q].lambda_rad;
            }
        }
        self.albedo_stage_only(ck, Some(&bad), cap, Some(true));
        for ps in ck
            .points
            .iter_mut()
            .filter(|ps| ps.seen && reflectance(ps) > 1.0)
        {
            let rd = luminance(Vec3::from_array(ps.rho_d));
            let rs = luminance(Vec3::from_array(ps.rho_s)).max(1e-30);
            let k = ((1.0 - rd).max(0.0) / (f0 * rs)).min(1.0);
            ps.rho_s = (Vec3::from_array(ps.rho_s) * k).to_array();
        }
        self.progress.message(&format!(
            "energy conservation: {count} points reflected more than they received and took a neighbour's lobe"
        ));
        count
    }

    /// Tries `lobes[p]` at every `candidate` point: its albedos refitted with its own lobe
    /// and with the new one (§4.2, on at most `cap` frames), it keeps the new lobe where
    /// the squared residual is at most `1 + tol` times its own's, and otherwise gets its
    /// state back as it came. Returns how many points changed.
    fn trial_lobes(
        &self,
        ck: &mut Checkpoint,
        candidate: &[bool],
        lobes: &[Option<TabulatedNdf>],
        cap: usize,
        tol: f64,
    ) -> usize {
        let before = ck.points.clone();
        let (r_own, _) = self.albedo_stage_only(ck, Some(candidate), cap, Some(true));
        for (ps, lobe) in ck.points.iter_mut().zip(lobes) {
            if let Some(ndf) = lobe {
                ps.ndf = ndf.samples;
                ps.lambda_rad = ndf.lambda_rad;
            }
        }
        let (r_new, _) = self.albedo_stage_only(ck, Some(candidate), cap, Some(true));
        let mut changed = 0;
        for p in (0..ck.points.len()).filter(|&p| candidate[p]) {
            match (r_own[p], r_new[p]) {
                (Some(a), Some(b)) if b.0 <= (1.0 + tol) * a.0 => changed += 1,
                _ => ck.points[p] = before[p].clone(),
            }
        }
        changed
    }

    /// The lobe consensus (not in the paper). Each point with a lobe and its neighbours
    /// with lobes ([`refine::neighbours`], at least three in all) elect their medoid: the
    /// lobe profile (`rho_s D`, [`refine::lobe_profile`]) with the least summed distance
    /// to the others. Where a point's own profile lies farther than
    /// [`CONSENSUS_MIN_DISTANCE`] from the medoid's, it takes the medoid's NDF and refits
    /// its albedos (§4.2, on at most `cap` frames); it keeps that where the squared
    /// residual is at most `1 + lobe_consensus` times that of its own lobe with its
    /// albedos refitted the same way, and otherwise gets its state back as it came. A
    /// real material is piecewise constant, while a lone point's fit can take a spike or
    /// a staircase that its trace barely prefers and a sun shows as a glint. `specular`
    /// is the object-wide decision already made (nothing to do where the lobes were
    /// dropped). Returns how many points changed.
    pub fn lobe_consensus(&self, ck: &mut Checkpoint, cap: usize, specular: bool) -> usize {
        let tol = self.params.lobe_consensus as f64;
        if tol <= 0.0 || !specular {
            return 0;
        }
        let has_lobe = |ps: &PointState| ps.seen && ps.rho_s.iter().any(|v| *v > 0.0);
        let profiles: Vec<Option<[f32; 24]>> = ck
            .points
            .iter()
            .map(|ps| {
                has_lobe(ps)
                    .then(|| refine::lobe_profile(&ps.ndf(), luminance(Vec3::from_array(ps.rho_s))))
            })
            .collect();
        let nbrs = self.neighbours();
        let k = self.params.refine_pool_neighbours.max(1);
        let medoid: Vec<Option<usize>> = (0..ck.points.len())
            .into_par_iter()
            .map(|p| {
                let own = profiles[p].as_ref()?;
                let mut set = vec![p];
                set.extend(
                    nbrs.get(p)
                        .into_iter()
                        .flatten()
                        .take(k)
                        .map(|&q| q as usize)
                        .filter(|&q| profiles[q].is_some()),
                );
                if set.len() < 3 {
                    return None;
                }
                let prof = |i: usize| profiles[i].as_ref().expect("filtered");
                let (m, _) = set
                    .iter()
                    .map(|&a| {
                        let d: f32 = set
                            .iter()
                            .map(|&b| refine::lobe_distance(prof(a), prof(b)))
                            .sum();
                        (a, d)
                    })
                    .min_by(|x, y| x.1.total_cmp(&y.1).then(x.0.cmp(&y.0)))?;
                (m != p && refine::lobe_distance(own, prof(m)) > CONSENSUS_MIN_DISTANCE)
                    .then_some(m)
            })
            .collect();
        let candidate: Vec<bool> = medoid.iter().map(Option::is_some).collect();
        if !candidate.iter().any(|c| *c) {
            return 0;
        }
        let lobes: Vec<Option<TabulatedNdf>> = medoid
            .iter()
            .map(|m| m.map(|m| ck.points[m].ndf()))
            .collect();
        let changed = self.trial_lobes(ck, &candidate, &lobes, cap, tol);
        self.progress.message(&format!(
            "lobe consensus: {changed} of {} points that differ from their neighbourhood's medoid lobe took it",
            candidate.iter().filter(|c| **c).count()
        ));
        changed
    }

    /// The result of a checkpoint as it stands.
    fn reconstruction(&self, ck: Checkpoint, edges: CubeMap) -> Reconstruction {
        let maps = self.maps_of(&ck);
        let lighting = Self::lighting_map(&ck).resampled(self.params.lighting_max_n);
        Reconstruction {
            maps,
            lighting,
            edges,
            checkpoint: ck,
        }
    }

    /// Whether [`Solver::footprint_albedos`] solves anything for `ck`: every point is
    /// diffuse-only and [`Params::footprint_samples_per_axis`] is not 0.
    pub fn footprint_applies(&self, ck: &Checkpoint) -> bool {
        self.params.footprint_samples_per_axis > 0
            && ck.points.iter().any(|p| p.seen)
            && ck.points.iter().all(|p| p.rho_s.iter().all(|v| *v == 0.0))
    }

    /// [`footprint`]: where every point of `rec` is diffuse-only and
    /// [`Params::footprint_samples_per_axis`] is not 0, its diffuse albedos solved jointly
    /// over the pixel footprints of their observations (`mesh` is the traces' mesh; `cap`
    /// the observations per point the last albedo fit used, 0 for all), and its diffuse
    /// albedo map updated.
    /// Otherwise `rec` as it is and `None`.
    pub fn footprint_albedos(
        &self,
        mesh: &crate::mesh::Mesh,
        rec: Reconstruction,
        cap: usize,
    ) -> (Reconstruction, Option<footprint::FootprintStats>) {
        let s = self
            .params
            .footprint_samples_per_axis
            .min(footprint::MAX_SAMPLES_PER_AXIS);
        if !self.footprint_applies(&rec.checkpoint) {
            return (rec, None);
        }
        let t = Instant::now();
        let tr = self.traces;
        let mut rec = rec;
        let ck = &mut rec.checkpoint;
        let env = Lighting::new(Self::lighting_map(ck));
        let min_cos = self.params.diffuse_only_min_cos_view;
        let solve: Vec<bool> = ck.points.iter().map(|p| p.seen).collect();
        let frames: Vec<Vec<usize>> = (0..tr.n_points())
            .into_par_iter()
            .map(|p| {
                if solve[p] {
                    footprint::fitted_frames(tr, p, cap, min_cos)
                } else {
                    Vec::new()
                }
            })
            .collect();
        let mut rho_d: Vec<Vec3> = ck
            .points
            .iter()
            .map(|p| Vec3::from_array(p.rho_d))
            .collect();
        self.progress
            .stage("albedo over pixel footprints", tr.n_frames() as u64);
        let stats =
            footprint::solve_diffuse_albedos(tr, mesh, &env, &frames, &solve, &mut rho_d, s, |n| {
                self.progress.advance(n as u64)
            });
        // Only the diffuse albedos change; the other maps (the confidence included, which
        // is 0 without a specular share) stay as [`Solver::maps_of`] made them.
        for (p, (ps, d)) in ck.points.iter_mut().zip(&rho_d).enumerate() {
            if ps.seen {
                ps.rho_d = d.to_array();
                rec.maps.diffuse_albedo[tr.points.map_index[p] as usize] = ps.rho_d;
            }
        }
        self.progress.message(&format!(
            "  albedo over pixel footprints: {} observations, {} weights, relative RMS residual {:.4} -> {:.4} ({}), rows {:.1}s, solve {:.1}s",
            stats.rows,
            stats.entries,
            stats.relative_rms_before,
            stats.relative_rms_after,
            if stats.kept {
                "kept"
            } else {
                "not kept: the per-point fits stay"
            },
            stats.seconds_rows,
            stats.seconds_solve
        ));
        ck.seconds.albedo += t.elapsed().as_secs_f64();
        (rec, Some(stats))
    }

    /// The result maps of a checkpoint. A final albedo fit under the final lighting makes
    /// the albedos consistent with it.
    pub fn finish(&self, mut ck: Checkpoint, edges: CubeMap) -> Reconstruction {
        let t = Instant::now();
        if ck.iteration > 0 {
            let specular = Self::specular_decision(&ck);
            let (_, kept) = self.albedo_stage_only(&mut ck, None, 0, specular);
            let (_, ndf_s) = self.analytic_lobes(&mut ck, 0, kept, None);
            ck.seconds.ndf += ndf_s;
            self.lobe_consensus(&mut ck, 0, kept);
            self.conserve_energy(&mut ck, 0, kept);
            ck.seconds.albedo -= ndf_s;
        }
        ck.seconds.albedo += t.elapsed().as_secs_f64();
        self.reconstruction(ck, edges)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn convergence_needs_the_change_below_the_tolerance_in_consecutive_iterations() {
        let entry = |iteration: usize, relative_change: f64| IterationStats {
            iteration,
            relative_change,
            ..Default::default()
        };
        // The initialisation (iteration 0) records no change; it never counts as one.
        let history = [entry(0, 0.0), entry(1, 0.9), entry(2, 0.008)];
        let params = |needed: usize| Params {
            convergence_iterations: needed,
            ..Params::default()
        };
        // A stall after a large change is not convergence under the default 2 ...
        assert!(!params(2).converged_after(&history[..2], 0.008));
        // ... two changes below 1% in a row are, and a change above it never is.
        assert!(params(2).converged_after(&history, 0.004));
        assert!(!params(2).converged_after(&history, 0.02));
        // 1 is the paper-literal rule (and checkpoints written before the key).
        assert!(params(1).converged_after(&history[..2], 0.008));
        // 3 needs three changes; the initialisation's entry does not make up the count.
        assert!(!params(3).converged_after(&[entry(0, 0.0), entry(1, 0.005)], 0.005));
        assert!(!params(3).converged_after(&history[..1], 0.0));
        let three = [entry(0, 0.0), entry(1, 0.005), entry(2, 0.005)];
        assert!(params(3).converged_after(&three, 0.005));
        // Old checkpoints without the key resume with the old rule.
        let mut json = serde_json::to_value(Params::default()).unwrap();
        json.as_object_mut()
            .unwrap()
            .remove("convergence_iterations");
        let old: Params = serde_json::from_value(json).unwrap();
        assert_eq!(old.convergence_iterations, 1);
    }

    #[test]
    fn a_checkpoint_resumes_under_other_iterations_and_final_pass_keys_only() {
        let ck = Checkpoint {
            format: CHECKPOINT_FORMAT.into(),
            params: Params::default(),
            input_signature: String::new(),
            iteration: 2,
            tau_r_fraction: 0.1,
            lighting_n: 0,
            lighting: Vec::new(),
            points: Vec::new(),
            history: Vec::new(),
            seconds: StageSeconds::default(),
            converged: false,
            edges_n: 0,
            edges: Vec::new(),
        };
        let with = |f: &dyn Fn(&mut Params)| {
            let mut p = Params::default();
            f(&mut p);
            ck.resumable_with(&p)
        };
        assert!(with(&|_| {}));
        assert!(with(&|p| p.iterations = 9));
        assert!(with(&|p| p.densify_refine_ratio = 1.0));
        assert!(with(&|p| p.densify_observations = 0));
        assert!(with(&|p| p.densify_refine_observations = 0));
        assert!(with(&|p| p.lobe_consensus = 0.0));
        assert!(with(&|p| p.analytic_lobes = 0.5));
        assert!(with(&|p| p.footprint_samples_per_axis = 1));
        // What the alternation reads is refused, even where the final pass reads it too.
        assert!(!with(&|p| p.seed = 7));
        assert!(!with(&|p| p.refine_observations = 40));
        assert!(!with(&|p| p.solve_points = 500));
        assert!(!with(&|p| p.refine_pool_neighbours = 4));
        assert!(!with(&|p| p.min_cos_view = 0.1));
        assert_eq!(ck.edges_map(), None);
        // Checkpoints from before the trace cut was a key sampled at 0.1.
        let mut json = serde_json::to_value(Params::default()).unwrap();
        json.as_object_mut().unwrap().remove("min_cos_view");
        let old: Params = serde_json::from_value(json).unwrap();
        assert_eq!(old.min_cos_view, 0.1);
    }

    #[test]
    fn percentile_picks_order_statistics() {
        assert_eq!(percentile(vec![3.0, 1.0, 2.0], 0.0), 1.0);
        assert_eq!(percentile(vec![3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(percentile(vec![3.0, 1.0, 2.0], 1.0), 3.0);
    }

    #[test]
    fn bandwidth_from_core_keeps_beckmann_and_narrows_heavy_tails() {
        // The tables hold 99.5% of the energy and are renormalised, so their `e` angle is
        // the analytic lobe's `0.995 e` angle.
        let at = |e: f32| e * crate::ndf::DEFAULT_ENERGY_FRACTION;
        // Beckmann: tan^2 theta_e = -m^2 ln(1 - e), so the core-based angle is the 95%
        // angle itself (to the table's accuracy).
        for m in [0.05f32, 0.2, 0.4] {
            let ndf = TabulatedNdf::beckmann(m);
            let e95 = bandwidth_angle_rad(&ndf, 0.95, false);
            let core = bandwidth_angle_rad(&ndf, 0.95, true);
            let analytic = (-m * m * (1.0 - at(0.95)).ln()).sqrt().atan();
            assert!(
                (e95 / analytic - 1.0).abs() < 0.03,
                "m {m}: e95 {e95} vs {analytic}"
            );
            assert!(core / e95 > 0.95, "m {m}: core {core} vs e95 {e95}");
        }
        // GGX: tan^2 theta_e = alpha^2 e / (1 - e), so the 95% angle is sqrt(19) times
        // the 50% angle; the core-based angle is 2.08 / sqrt(19) of it.
        let ndf = TabulatedNdf::ggx(0.05);
        let e95 = bandwidth_angle_rad(&ndf, 0.95, false);
        let core = bandwidth_angle_rad(&ndf, 0.95, true);
        let analytic = (0.05f32 * (at(0.95) / (1.0 - at(0.95))).sqrt()).atan();
        assert!(
            (e95 / analytic - 1.0).abs() < 0.03,
            "GGX e95 {e95} vs {analytic}"
        );
        let expect = BECKMANN_E95_PER_E50 * 0.05f32.atan();
        assert!(
            (core / expect - 1.0).abs() < 0.1,
            "GGX core {core} vs {expect}"
        );
    }
}
