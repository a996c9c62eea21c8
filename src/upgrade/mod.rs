//! The self-calibration upgrade (the paper's sections 3 and 4.2): from projective cameras N_i
//! and the known hand motions B_1i = hand_i_from_hand_1 to the 4x4 Y_1 with
//!   N_1 Y_1 B_1i = lambda_i N_i Y_1   (eq. 6),
//! so that M = N_1 Y_1 = C X (eq. 4), P_j = Y_1^-1 S_j (metric points in the hand_1 frame),
//! and the RQ decomposition of M gives the intrinsics C and X = cam_from_hand (eq. 17).
//!
//! - Linear step (section 4.2, docs/conventions.md): from an approximation M_0 = C_0 X_0, each view
//!   gives N_i Y_1 = mu_i M_0 B_1i, 12 equations linear and homogeneous in the 16 entries of Y_1
//!   and mu_i; all views are stacked and solved in the least-squares sense (the smallest
//!   eigenvector of the system's normal matrix, formed from its structure). Image coordinates are normalised
//!   (Hartley) and translations divided by their mean length L (hand coordinates in units of L:
//!   B~ = D B D^-1, Y = Y~ D, D = diag(1, 1, 1, L)), else the system is badly conditioned.
//! - Nonlinear step: Levenberg-Marquardt on Y_1 (unit Frobenius norm, 15 dof) over all the
//!   constraints of eq. 6, in a normalised form that stays well conditioned: the scale of both
//!   sides is divided out, e_i = A_i / |A_i| - sign(<A_i, C_i>) C_i / |C_i| with
//!   A_i = N_1 Y_1 B_1i, C_i = N_i Y_1 (12 residuals a view, independent of lambda_i).

pub mod sequence;

use nalgebra::{DMatrix, DVector, Matrix3, Matrix3x4, Matrix4, SVector};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::Rigid;

/// Initial approximation and stopping rules.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UpgradeOptions {
    /// Focal length guess, px; 0: the larger image side.
    pub focal_guess_px: f64,
    /// Hand-eye rotation guess (cam_from_hand) as a rotation vector, deg; `None`: try the 24
    /// axis-aligned rotations and keep the start that ends with the lowest cost.
    pub hand_eye_rotation_guess_deg: Option<[f64; 3]>,
    /// Hand-eye translation guess (cam_from_hand), mm.
    pub hand_eye_translation_guess_mm: [f64; 3],
    pub max_iterations: usize,
}

impl Default for UpgradeOptions {
    fn default() -> Self {
        UpgradeOptions {
            focal_guess_px: 0.0,
            hand_eye_rotation_guess_deg: None,
            hand_eye_translation_guess_mm: [0.0; 3],
            max_iterations: 100,
        }
    }
}

impl UpgradeOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.focal_guess_px >= 0.0 && self.focal_guess_px.is_finite()) {
            return Err(
                "upgrade.focal_guess_px must be a number >= 0 (0: the larger image side)".into(),
            );
        }
        if self
            .hand_eye_rotation_guess_deg
            .is_some_and(|r| r.iter().any(|v| !v.is_finite()))
        {
            return Err("upgrade.hand_eye_rotation_guess_deg must be finite".into());
        }
        if self
            .hand_eye_translation_guess_mm
            .iter()
            .any(|v| !v.is_finite())
        {
            return Err("upgrade.hand_eye_translation_guess_mm must be finite".into());
        }
        if self.max_iterations == 0 {
            return Err("upgrade.max_iterations must be at least 1".into());
        }
        Ok(())
    }
}

/// The outcome of one start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Start {
    /// Focal length guess of the start, px.
    #[serde(default)]
    pub focal_px: f64,
    /// cam_from_hand rotation of the start, as a rotation vector (deg).
    pub rotation_deg: [f64; 3],
    /// Sum of squared normalised residuals (`None` where not finite).
    pub linear_cost: Option<f64>,
    pub final_cost: Option<f64>,
    pub iterations: usize,
    /// Condition number of Y at the end (a near-singular Y is a degenerate solution).
    pub condition: Option<f64>,
    /// Whether the intrinsics it implies are those of a real camera ([`plausible`]).
    #[serde(default)]
    pub plausible: bool,
}

/// Bounds of a real camera's intrinsics, against which each start's solution is checked: the
/// equations (eq. 6) also have degenerate minima whose cost is low but whose camera is not
/// one (a skew of the order of the focal length, a principal point far outside the image).
pub const MAX_ASPECT: f64 = 1.5;
pub const MAX_SKEW_RATIO: f64 = 0.2;
pub const MIN_FOCAL_RATIO: f64 = 0.1;
pub const MAX_FOCAL_RATIO: f64 = 20.0;

/// Whether intrinsics C (pixels) are a real camera's for images of `width` x `height`.
pub fn plausible(c: &Matrix3<f64>, width: u32, height: u32) -> bool {
    let (au, av, r, u0, v0) = (c[(0, 0)], c[(1, 1)], c[(0, 1)], c[(0, 2)], c[(1, 2)]);
    let (w, h) = (width as f64, height as f64);
    let side = w.max(h);
    let finite = [au, av, r, u0, v0].iter().all(|v| v.is_finite());
    finite
        && au > 0.0
        && av > 0.0
        && (au / av) < MAX_ASPECT
        && (av / au) < MAX_ASPECT
        && r.abs() < MAX_SKEW_RATIO * au.min(av)
        && au.min(av) > MIN_FOCAL_RATIO * side
        && au.max(av) < MAX_FOCAL_RATIO * side
        && (-0.5 * w..1.5 * w).contains(&u0)
        && (-0.5 * h..1.5 * h).contains(&v0)
}

/// The solution of eq. 6.
#[derive(Debug, Clone)]
pub struct Solution {
    /// Y_1 (hand_1 coordinates in mm to projective coordinates).
    pub y: Matrix4<f64>,
    /// RMS of the weighted normalised residuals e_i.
    pub rms: f64,
    /// RMS of the weighted normalised residuals e_i of each view (0 for the reference).
    pub view_rms: Vec<f64>,
    pub starts: Vec<Start>,
}

/// The 24 rotations that map the coordinate axes onto the coordinate axes (det +1).
pub fn axis_aligned_rotations() -> Vec<Matrix3<f64>> {
    let mut out = Vec::new();
    let perms = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ];
    for p in perms {
        for signs in 0..8 {
            let mut m = Matrix3::zeros();
            for r in 0..3 {
                m[(r, p[r])] = if signs & (1 << r) != 0 { -1.0 } else { 1.0 };
            }
            if m.determinant() > 0.0 {
                out.push(m);
            }
        }
    }
    out
}

fn normalised(m: &Matrix3x4<f64>) -> Matrix3x4<f64> {
    m / m.norm().max(1e-300)
}

/// Residuals e_i of the nonlinear step (12 per view, views other than the reference).
/// Each view's residuals are weighted by `w[i]` (the inverse of their expected spread).
fn residuals(
    y: &Matrix4<f64>,
    n: &[Matrix3x4<f64>],
    b: &[Matrix4<f64>],
    w: &[f64],
    reference: usize,
    out: &mut Vec<f64>,
) {
    out.clear();
    let m = n[reference] * y;
    for i in 0..n.len() {
        if i == reference {
            continue;
        }
        let a = normalised(&(m * b[i]));
        let c = normalised(&(n[i] * y));
        let s = if a.dot(&c) >= 0.0 { 1.0 } else { -1.0 };
        out.extend((a - c * s).iter().map(|v| v * w[i]));
    }
}

fn cost(
    y: &Matrix4<f64>,
    n: &[Matrix3x4<f64>],
    b: &[Matrix4<f64>],
    w: &[f64],
    reference: usize,
) -> f64 {
    let mut r = Vec::new();
    residuals(y, n, b, w, reference, &mut r);
    r.iter().map(|v| v * v).sum()
}

/// The linear step: Y~ from N_i Y~ = mu_i M0 B~_1i, all views stacked: the unit vector
/// x = (Y~, mu) that minimises |A x|, A's right singular vector of the smallest singular value,
/// found as the eigenvector of A^T A of its smallest eigenvalue. A^T A is formed from its
/// structure, never from A's 12 k rows: the Y~ block is sum_i (N_i^T N_i) repeated for each of
/// Y~'s four columns, the coupling of Y~ with mu_i is -N_i^T (M0 B~_1i), and the mu block is
/// diagonal. The eigenvector is as exact as the SVD's where the smallest singular value is
/// well apart from the next (a unique solution); it takes a tenth of the work, which counts
/// here: the step runs once for each of the 72 starts.
pub fn linear(
    n: &[Matrix3x4<f64>],
    b: &[Matrix4<f64>],
    w: &[f64],
    m0: &Matrix3x4<f64>,
) -> Option<Matrix4<f64>> {
    let k = n.len();
    let mut ata = DMatrix::<f64>::zeros(16 + k, 16 + k);
    let mut ntn = Matrix4::<f64>::zeros();
    for i in 0..k {
        let ni = normalised(&n[i]) * w[i];
        let rhs = m0 * b[i];
        let rhs = rhs / rhs.norm().max(1e-300) * w[i];
        ntn += ni.transpose() * ni;
        // The row (i, r, c) of A is sum_q N_i[r, q] Y[q, c] - mu_i rhs[r, c]; Y[q, c] is
        // unknown 4 q + c.
        let coupling = ni.transpose() * rhs;
        for q in 0..4 {
            for c in 0..4 {
                ata[(4 * q + c, 16 + i)] = -coupling[(q, c)];
                ata[(16 + i, 4 * q + c)] = -coupling[(q, c)];
            }
        }
        ata[(16 + i, 16 + i)] = rhs.norm_squared();
    }
    for q in 0..4 {
        for p in 0..4 {
            for c in 0..4 {
                ata[(4 * q + c, 4 * p + c)] = ntn[(q, p)];
            }
        }
    }
    if !ata.iter().all(|v| v.is_finite()) {
        return None;
    }
    let eigen = ata.symmetric_eigen();
    let j = eigen.eigenvalues.imin();
    let y = Matrix4::from_fn(|q, c| eigen.eigenvectors[(4 * q + c, j)]);
    let norm = y.norm();
    (norm > 0.0).then(|| y / norm)
}

/// [`refine`]'s least squares: eq. 6's residuals over Y at unit norm, in the tangent space of
/// the unit sphere of 4x4 matrices (15 parameters).
struct YRefinement<'a> {
    n: &'a [Matrix3x4<f64>],
    b: &'a [Matrix4<f64>],
    w: &'a [f64],
    reference: usize,
}

fn as_vector(y: &Matrix4<f64>) -> SVector<f64, 16> {
    SVector::<f64, 16>::from_iterator(y.transpose().iter().copied())
}

/// [`YRefinement`]'s linearisation: the normal equations over the tangent space and its
/// basis at the linearisation point (a step is taken in that basis).
struct YNormal {
    dense: crate::optim::DenseNormal,
    basis: nalgebra::SMatrix<f64, 16, 15>,
}

impl crate::optim::Problem for YRefinement<'_> {
    type State = Matrix4<f64>;
    type Normal = YNormal;
    /// The move of Y's 16 entries (row-major).
    type Step = SVector<f64, 16>;

    fn cost(&self, y: &Matrix4<f64>) -> f64 {
        cost(y, self.n, self.b, self.w, self.reference)
    }

    fn linearise(&self, y: &Matrix4<f64>) -> YNormal {
        let v = as_vector(y);
        let basis: nalgebra::SMatrix<f64, 16, 15> = crate::geometry::tangent_basis(&v);
        let (mut r0, mut r1) = (Vec::new(), Vec::new());
        residuals(y, self.n, self.b, self.w, self.reference, &mut r0);
        let m = r0.len();
        // Forward differences.
        let mut jac = DMatrix::<f64>::zeros(m, 15);
        let h = 1e-7;
        for d in 0..15 {
            let vp = v + basis.column(d) * h;
            let yp = Matrix4::from_row_slice(vp.as_slice());
            residuals(&yp, self.n, self.b, self.w, self.reference, &mut r1);
            for k in 0..m {
                jac[(k, d)] = (r1[k] - r0[k]) / h;
            }
        }
        YNormal {
            dense: crate::optim::DenseNormal::from_jacobian(&jac, &DVector::from_vec(r0)),
            basis,
        }
    }

    fn solve(&self, n: &YNormal, lambda: f64) -> Option<SVector<f64, 16>> {
        crate::optim::solve_dense(&n.dense, lambda).map(|step| n.basis * step)
    }

    fn apply(&self, y: &Matrix4<f64>, step: &SVector<f64, 16>) -> Matrix4<f64> {
        let vn = as_vector(y) + step;
        Matrix4::from_row_slice((vn / vn.norm()).as_slice())
    }
}

/// Levenberg-Marquardt on Y (unit norm), numerical Jacobian in the tangent space; returns Y,
/// its cost and the iterations run.
pub fn refine(
    y0: &Matrix4<f64>,
    n: &[Matrix3x4<f64>],
    b: &[Matrix4<f64>],
    w: &[f64],
    reference: usize,
    max_iterations: usize,
) -> (Matrix4<f64>, f64, usize) {
    let problem = YRefinement { n, b, w, reference };
    let options = crate::optim::Options::new(max_iterations, 1e-12);
    let (y, report, _) = crate::optim::minimise(&problem, *y0 / y0.norm(), &options, &mut |_| {});
    (y, report.cost, report.iterations)
}

/// Focal length guesses of the default search, as multiples of the larger image side: lenses
/// range from wide angle (f about half the side) to narrow (f about twice the side); each guess
/// lies within a factor of sqrt(2) of any focal length in that range, well inside the linear
/// step's basin (the sample converges from -60% to +200%).
pub const FOCAL_GUESS_FACTORS: [f64; 3] = [1.0, 0.5, 2.0];

/// Hartley-style normalisation of the image, shared by every camera and by M0.
fn image_normalisation(width: u32, height: u32) -> Matrix3<f64> {
    let s = std::f64::consts::SQRT_2 / (0.5 * (width as f64).hypot(height as f64));
    Matrix3::new(
        s,
        0.0,
        -s * (width as f64 - 1.0) / 2.0,
        0.0,
        s,
        -s * (height as f64 - 1.0) / 2.0,
        0.0,
        0.0,
        1.0,
    )
}

/// Eq. 6 in normalised coordinates: image coordinates by T (Hartley), translations in units of
/// their mean length l (B~ = D B D^-1, Y = Y~ D, D = diag(1, 1, 1, l)).
struct Normalised {
    t: Matrix3<f64>,
    nn: Vec<Matrix3x4<f64>>,
    bs: Vec<Matrix4<f64>>,
    l: f64,
    d: Matrix4<f64>,
    dinv: Matrix4<f64>,
}

impl Normalised {
    fn new(n: &[Matrix3x4<f64>], hand_from_ref: &[Rigid], width: u32, height: u32) -> Self {
        let t = image_normalisation(width, height);
        let nn: Vec<Matrix3x4<f64>> = n.iter().map(|p| normalised(&(t * p))).collect();
        let l = (hand_from_ref
            .iter()
            .map(|b| b.translation.vector.norm())
            .sum::<f64>()
            / (hand_from_ref.len().max(2) - 1) as f64)
            .max(1e-9);
        let d = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, 1.0, 1.0, l));
        let dinv = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, 1.0, 1.0, 1.0 / l));
        let bs: Vec<Matrix4<f64>> = hand_from_ref
            .iter()
            .map(|b| d * b.to_homogeneous() * dinv)
            .collect();
        Normalised {
            t,
            nn,
            bs,
            l,
            d,
            dinv,
        }
    }
}

/// Solves eq. 6 for Y_1. `n`: the projective cameras of the views; `hand_from_ref[i]` =
/// B_1i = hand_i_from_hand_ref (mm); `reference`: the index of position 1; `width, height`:
/// the image size (for the normalisation and the default focal length); `weights[i]`: the
/// weight of view i's residuals (see [`observation_weights`]).
///
/// Starts: each focal guess (`focal_guess_px`, or [`FOCAL_GUESS_FACTORS`] times the larger
/// side) with each hand-eye rotation guess (the given one, or the 24 axis-aligned ones). The
/// kept start is the lowest-cost one whose camera is real ([`plausible`]), else the
/// lowest-cost one.
pub fn solve(
    n: &[Matrix3x4<f64>],
    hand_from_ref: &[Rigid],
    weights: &[f64],
    reference: usize,
    width: u32,
    height: u32,
    o: &UpgradeOptions,
) -> Option<Solution> {
    let w = weights;
    let Normalised {
        t,
        nn,
        bs,
        l,
        d,
        dinv: _,
    } = Normalised::new(n, hand_from_ref, width, height);
    let side = width.max(height) as f64;
    let focals: Vec<f64> = if o.focal_guess_px > 0.0 {
        vec![o.focal_guess_px]
    } else {
        FOCAL_GUESS_FACTORS.iter().map(|k| k * side).collect()
    };
    let rotations: Vec<Matrix3<f64>> = match o.hand_eye_rotation_guess_deg {
        Some(r) => vec![*nalgebra::Rotation3::from_scaled_axis(
            nalgebra::Vector3::from(r).map(f64::to_radians),
        )
        .matrix()],
        None => axis_aligned_rotations(),
    };
    let tg = nalgebra::Vector3::from(o.hand_eye_translation_guess_mm) / l;
    // Every start is independent: they run in parallel, and are judged afterwards in their
    // fixed order, so the choice does not depend on the threads.
    let pairs: Vec<(f64, &Matrix3<f64>)> = focals
        .iter()
        .flat_map(|&f| rotations.iter().map(move |r| (f, r)))
        .collect();
    let outcomes: Vec<Option<(Start, Matrix4<f64>, f64, f64, bool)>> = pairs
        .par_iter()
        .map(|&(f, r)| {
            let c0 = t * Matrix3::new(
                f,
                0.0,
                (width as f64 - 1.0) / 2.0,
                0.0,
                f,
                (height as f64 - 1.0) / 2.0,
                0.0,
                0.0,
                1.0,
            );
            let mut x0 = Matrix3x4::zeros();
            x0.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
            x0.set_column(3, &tg);
            let m0 = c0 * x0;
            let y_lin = linear(&nn, &bs, w, &m0)?;
            let linear_cost = cost(&y_lin, &nn, &bs, w, reference);
            let (y, c, iterations) = refine(&y_lin, &nn, &bs, w, reference, o.max_iterations);
            // A (near-)singular Y is a degenerate solution of the homogeneous system, not an
            // upgrade.
            let sv = y.svd(false, false).singular_values;
            let cond = sv.max() / sv.min().max(1e-300);
            let rv = nalgebra::UnitQuaternion::from_rotation_matrix(
                &nalgebra::Rotation3::from_matrix_unchecked(*r),
            )
            .scaled_axis()
            .map(f64::to_degrees);
            let finite = |v: f64| v.is_finite().then_some(v);
            // The camera this start implies, in pixels: C = T^-1 C~ (T is upper triangular).
            // A singular camera matrix is no camera: the start is not plausible.
            let c_px = decompose(&(nn[reference] * y))
                .map(|(cn, _, _)| t.try_inverse().map(|ti| ti * cn).unwrap_or(cn))
                .map(|c| c / c[(2, 2)]);
            let real = c_px.is_some_and(|c| plausible(&c, width, height));
            let c_px = c_px.unwrap_or_else(Matrix3::zeros);
            tracing::debug!(target: "armcal::upgrade", camera = ?[c_px[(0,0)], c_px[(1,1)], c_px[(0,1)], c_px[(0,2)], c_px[(1,2)]], focal_px = f, rotation_deg = ?[rv.x, rv.y, rv.z], linear_cost, final_cost = c, condition = cond, plausible = real, "start");
            let start = Start {
                focal_px: f,
                rotation_deg: [rv.x, rv.y, rv.z],
                linear_cost: finite(linear_cost),
                final_cost: finite(c),
                iterations,
                condition: finite(cond),
                plausible: real,
            };
            Some((start, y, c, cond, real))
        })
        .collect();
    let mut best: Option<(Matrix4<f64>, f64, bool)> = None;
    let mut starts = Vec::new();
    for (start, y, c, cond, real) in outcomes.into_iter().flatten() {
        starts.push(start);
        if c.is_finite() && cond < 1e8 {
            // A real camera beats any degenerate minimum; among equals the lower cost wins.
            let better = match &best {
                None => true,
                Some((_, bc, breal)) => (real, -c) > (*breal, -*bc),
            };
            if better {
                best = Some((y, c, real));
            }
        }
    }
    let (y, c, _) = best?;
    let residual_count = 12 * (n.len() - 1);
    let mut r = Vec::new();
    residuals(&y, &nn, &bs, w, reference, &mut r);
    let view_rms = rms_per_view(&r, n.len(), reference);
    // Back to pixels and mm: N_i = T^-1 N~_i (up to scale), Y = Y~ D.
    Some(Solution {
        y: y * d,
        rms: (c / residual_count as f64).sqrt(),
        view_rms,
        starts,
    })
}

/// The weight of each view's residuals in eq. 6: a projective camera resected from n points is
/// known to about 1/sqrt(n), so its residual is divided by that spread relative to the
/// best-observed view's, w_i = sqrt(n_i / n_max). A view on a dozen points then counts for
/// little beside views on thousands, instead of pulling the solution as much as they do.
pub fn observation_weights(observations: &[usize]) -> Vec<f64> {
    let most = observations.iter().copied().max().unwrap_or(1).max(1) as f64;
    observations
        .iter()
        .map(|&k| (k as f64 / most).sqrt())
        .collect()
}

/// A view whose eq. 6 residual exceeds this multiple of the views' median is an outlier of
/// the projective reconstruction (a camera resected into a wrong configuration), ...
pub const OUTLIER_VIEW_RATIO: f64 = 4.0;
/// ... provided it also exceeds this floor: below it a view agrees with the robot motion to
/// the level of image noise (the sample's and tabb1's views: 1e-4 to 1e-3).
pub const OUTLIER_VIEW_FLOOR: f64 = 2e-3;
/// Fewer than half of the views may be left out as outliers ([`max_outlier_views`]): the views
/// that agree must be a majority, the most least trimmed squares can tell from a chance
/// agreement (its breakdown point). A reconstruction with fewer that agree is wrong as a whole.
pub fn max_outlier_views(views: usize) -> usize {
    views.saturating_sub(1) / 2
}

/// The solution of eq. 6 on the views that agree with it.
#[derive(Debug, Clone)]
pub struct RobustSolution {
    pub solution: Solution,
    /// Indices (into the input) of the views kept.
    pub kept: Vec<usize>,
    /// Views left out, in order, with their residual when they were left out.
    pub outliers: Vec<(usize, f64)>,
}

/// Concentration rounds of [`solve_robust`] from each start, at most (each round refines on
/// the views kept and keeps those that then agree).
const MAX_TRIM_ROUNDS: usize = 6;

/// The RMS of each view's 12 residuals in `r` (as [`residuals`] lays them out: every view but
/// the reference, in order), 0 for the reference.
fn rms_per_view(r: &[f64], views: usize, reference: usize) -> Vec<f64> {
    let mut out = vec![0.0; views];
    for (k, i) in (0..views).filter(|&i| i != reference).enumerate() {
        out[i] = (r[12 * k..12 * k + 12].iter().map(|v| v * v).sum::<f64>() / 12.0).sqrt();
    }
    out
}

/// The weighted eq. 6 residual of every view of `sys` (0 for the reference) under Y_1 = `y`
/// (pixels and mm), whether or not the view was solved for: the measure by which
/// [`solve_robust`] compares views, on one normalisation for all of them.
fn view_residuals(
    sys: &Normalised,
    y: &Matrix4<f64>,
    weights: &[f64],
    reference: usize,
) -> Vec<f64> {
    let mut r = Vec::new();
    residuals(
        &(y * sys.dinv),
        &sys.nn,
        &sys.bs,
        weights,
        reference,
        &mut r,
    );
    rms_per_view(&r, sys.nn.len(), reference)
}

/// The views (indices, the reference among them) whose residual `res` agrees with the rest:
/// at most [`OUTLIER_VIEW_RATIO`] times the median of the other views' residuals, or below
/// [`OUTLIER_VIEW_FLOOR`]. Fewer than half of the views can be outliers ([`max_outlier_views`]),
/// so the median is an inlier's.
fn agreeing_views(res: &[f64], reference: usize) -> Vec<usize> {
    let mut others: Vec<f64> = (0..res.len())
        .filter(|&i| i != reference)
        .map(|i| res[i])
        .collect();
    others.sort_by(|a, b| a.total_cmp(b));
    let median = others.get(others.len() / 2).copied().unwrap_or(0.0);
    let bound = (OUTLIER_VIEW_RATIO * median).max(OUTLIER_VIEW_FLOOR);
    (0..res.len())
        .filter(|&i| i == reference || res[i] <= bound)
        .collect()
}

/// Eq. 6 solved on the views that agree with it. From a start set of views: solve, keep the
/// views that agree under that solution ([`agreeing_views`]; the majority of smallest
/// residuals where fewer agree), refine on them, until the set stays (the concentration steps
/// of least trimmed squares). Three starts: every view, the best-observed majority (highest
/// `weights`), and the majority most tied to the reference (grown from it, each time by the
/// view sharing the most points, `ties`, with the views chosen). The last is there because a
/// projective reconstruction need not be one projective frame: a group of views tied to the
/// rest only by few points, or by points on one plane (which fix a 3-D homography only up to
/// the four-parameter family that keeps the plane), reprojects well in a frame of its own,
/// however many points its views share among themselves; such a group can be better observed
/// than the views in the reference's frame, and then fills the best-observed start. The
/// winner has a real camera, a majority of smallest residuals whose motions determine Y_1 (the motion check's conditions), and the lowest sum of their squares (the
/// least trimmed squares objective). Several wrongly resected views pull a solution on every
/// view towards them and so hide one another from a test that leaves out one view at a time;
/// a start without them cannot be pulled. A majority whose motions leave eq. 6 underdetermined
/// (pure translations, rotations about one axis) fits itself exactly at the expense of the
/// rest, so it does not count.
///
/// Eq. 6 is then solved again (every start) on the agreeing views; the others, the worst
/// first and at most [`max_outlier_views`], are the outliers; where that solution is no real
/// camera and the winner's own solution is, the views the winner was fitted on are kept
/// instead. The reference view is never left out.
pub fn solve_robust(
    n: &[Matrix3x4<f64>],
    hand_from_ref: &[Rigid],
    weights: &[f64],
    ties: &[Vec<usize>],
    reference: usize,
    width: u32,
    height: u32,
    o: &UpgradeOptions,
) -> Option<RobustSolution> {
    let k = n.len();
    let max_out = max_outlier_views(k);
    let sel = Selection {
        n,
        hand_from_ref,
        weights,
        reference,
        size: (width, height),
        o,
        majority: k - max_out.min(k),
        every_view: Normalised::new(n, hand_from_ref, width, height),
    };
    let all: Vec<usize> = (0..k).collect();
    if max_out == 0 || k <= 4 {
        return Some(RobustSolution {
            solution: sel.solve_on(&all)?,
            kept: all,
            outliers: Vec::new(),
        });
    }
    let best_observed = sel.smallest(&weights.iter().map(|w| -w).collect::<Vec<f64>>());
    let mut best: Option<((bool, bool, f64), Vec<f64>, Vec<usize>)> = None;
    // Each start's full solution, reused where the views kept at the end are a start's.
    let mut solved: Vec<(Vec<usize>, Solution)> = Vec::new();
    let most_tied = sel.most_tied(ties);
    let mut starts = vec![all.clone(), best_observed];
    if !starts.contains(&most_tied) {
        starts.push(most_tied);
    }
    for start in starts {
        let Some(first) = sel.solve_on(&start) else {
            continue;
        };
        let y0 = first.y;
        solved.push((start.clone(), first));
        let (y, fitted_on) = sel.trim(start, y0)?;
        let res = sel.residuals_under(&y);
        let trimmed = sel.smallest(&res);
        let cost: f64 = trimmed.iter().map(|&i| res[i] * res[i]).sum();
        let score = (sel.real(&y), sel.determined(&trimmed), -cost);
        tracing::debug!(target: "armcal::upgrade", majority = ?trimmed, cost, real = score.0, determined = score.1, residuals = ?res, "eq. 6 from a start set");
        if cost.is_finite() && best.as_ref().is_none_or(|b| score > b.0) {
            best = Some((score, res, fitted_on));
        }
    }
    let (_, res, fitted_on) = best?;
    let agree = agreeing_views(&res, reference);
    let outliers_beside = |set: &[usize], limit: usize| {
        let mut out: Vec<(usize, f64)> = (0..k)
            .filter(|i| !set.contains(i))
            .map(|i| (i, res[i]))
            .collect();
        out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        out.truncate(limit);
        out
    };
    let outliers = outliers_beside(&agree, max_out);
    let kept: Vec<usize> = (0..k)
        .filter(|i| !outliers.iter().any(|o| o.0 == *i))
        .collect();
    let cached = |set: &[usize]| {
        solved
            .iter()
            .find(|(s, _)| s == set)
            .map(|(_, sol)| sol.clone())
    };
    let solution = match cached(&kept) {
        Some(sol) => sol,
        None => sel.solve_on(&kept)?,
    };
    // The agreeing views are judged against the median of every view's residual; where the
    // views of frames of their own are nearly half, that median is theirs as much as the
    // majority's, and views that lie within 4 times it can still pull the solution off a real
    // camera. Then the views the winning solution was fitted on (its trimmed set) are kept.
    if !sel.real(&solution.y) && fitted_on != kept {
        if let Some(alt) = cached(&fitted_on).or_else(|| sel.solve_on(&fitted_on)) {
            if sel.real(&alt.y) {
                let outliers = outliers_beside(&fitted_on, k);
                return Some(RobustSolution {
                    solution: alt,
                    kept: fitted_on,
                    outliers,
                });
            }
        }
    }
    Some(RobustSolution {
        solution,
        kept,
        outliers,
    })
}

/// The views of [`solve_robust`] and what its search asks of a set of them.
struct Selection<'a> {
    n: &'a [Matrix3x4<f64>],
    hand_from_ref: &'a [Rigid],
    weights: &'a [f64],
    reference: usize,
    size: (u32, u32),
    o: &'a UpgradeOptions,
    /// Views a kept set holds.
    majority: usize,
    every_view: Normalised,
}

impl Selection<'_> {
    /// The cameras, motions and weights of `set`, and the reference's place in it.
    fn subset(&self, set: &[usize]) -> (Vec<Matrix3x4<f64>>, Vec<Rigid>, Vec<f64>, Option<usize>) {
        let sub_n: Vec<Matrix3x4<f64>> = set.iter().map(|&i| self.n[i]).collect();
        let sub_b: Vec<Rigid> = set.iter().map(|&i| self.hand_from_ref[i]).collect();
        let sub_w: Vec<f64> = set.iter().map(|&i| self.weights[i]).collect();
        let r = set.iter().position(|&i| i == self.reference);
        (sub_n, sub_b, sub_w, r)
    }

    /// eq. 6 solved on `set` (linear step, then nonlinear).
    fn solve_on(&self, set: &[usize]) -> Option<Solution> {
        let (sub_n, sub_b, sub_w, r) = self.subset(set);
        solve(&sub_n, &sub_b, &sub_w, r?, self.size.0, self.size.1, self.o)
    }

    /// Every view's residual of eq. 6 under `y`.
    fn residuals_under(&self, y: &Matrix4<f64>) -> Vec<f64> {
        view_residuals(&self.every_view, y, self.weights, self.reference)
    }

    /// The reference and the majority - 1 other views of smallest `score`, in index order.
    fn smallest(&self, score: &[f64]) -> Vec<usize> {
        let mut others: Vec<usize> = (0..self.n.len()).filter(|&i| i != self.reference).collect();
        others.sort_by(|&a, &b| score[a].total_cmp(&score[b]).then(a.cmp(&b)));
        others.truncate(self.majority - 1);
        others.push(self.reference);
        others.sort_unstable();
        others
    }

    /// The reference and the majority - 1 other views grown from it greedily, each time the
    /// view sharing the most points (`ties[i][j]`: points seen in views i and j) with those
    /// chosen (the lower index on a tie), in index order.
    fn most_tied(&self, ties: &[Vec<usize>]) -> Vec<usize> {
        let tie = |i: usize, j: usize| ties.get(i).and_then(|t| t.get(j)).copied().unwrap_or(0);
        let mut set = vec![self.reference];
        while set.len() < self.majority {
            let next = (0..self.n.len())
                .filter(|i| !set.contains(i))
                .max_by_key(|&i| {
                    (
                        set.iter().map(|&j| tie(i, j)).sum::<usize>(),
                        usize::MAX - i,
                    )
                });
            match next {
                Some(i) => set.push(i),
                None => break,
            }
        }
        set.sort_unstable();
        set
    }

    /// The views that agree with residuals `res`, or the majority of smallest ones where
    /// fewer agree.
    fn keep(&self, res: &[f64]) -> Vec<usize> {
        let agree = agreeing_views(res, self.reference);
        if agree.len() >= self.majority {
            agree
        } else {
            self.smallest(res)
        }
    }

    /// Whether Y_1 implies a real camera: views that agree with a degenerate solution are no
    /// consensus.
    fn real(&self, y: &Matrix4<f64>) -> bool {
        decompose(&(self.n[self.reference] * y))
            .is_some_and(|(c, _, _)| plausible(&(c / c[(2, 2)]), self.size.0, self.size.1))
    }

    /// Whether the motions of a set of views determine Y_1 (the motion check's conditions at
    /// its default limits): a set of pure translations, or of rotations about one axis, fits
    /// any of a family of solutions, so its small residuals say nothing.
    fn determined(&self, set: &[usize]) -> bool {
        let base_from_hand: Vec<Rigid> = std::iter::once(self.reference)
            .chain(set.iter().copied().filter(|&i| i != self.reference))
            .map(|i| self.hand_from_ref[i].inverse())
            .collect();
        crate::motion::check(&base_from_hand, &crate::motion::MotionOptions::default()).verdict
            != crate::motion::Verdict::Fail
    }

    /// From `start` solved at `y`: rounds of keeping the views that agree and refining on them
    /// (the nonlinear step alone, from the current solution), until the set stays or the
    /// solution would stop being a real camera. The solution and the views it was fitted on;
    /// `None` where a kept set lost the reference.
    fn trim(&self, start: Vec<usize>, y: Matrix4<f64>) -> Option<(Matrix4<f64>, Vec<usize>)> {
        let (mut set, mut y) = (start, y);
        for _ in 0..MAX_TRIM_ROUNDS {
            let next = self.keep(&self.residuals_under(&y));
            if next == set {
                break;
            }
            let (sub_n, sub_b, sub_w, r) = self.subset(&next);
            let sys = Normalised::new(&sub_n, &sub_b, self.size.0, self.size.1);
            let (y_n, _, _) = refine(
                &(y * sys.dinv),
                &sys.nn,
                &sys.bs,
                &sub_w,
                r?,
                self.o.max_iterations,
            );
            let y_next = y_n * sys.d;
            if self.real(&y) && !self.real(&y_next) {
                break;
            }
            y = y_next;
            set = next;
        }
        Some((y, set))
    }
}

/// RQ decomposition of M = (C R | C t) (eq. 17): C upper triangular with positive diagonal and
/// C[2][2] = 1, R a rotation (det +1; M is negated first if needed), t = C^-1 (last column).
/// `None` where M's left 3x3 block is singular: no camera has that matrix.
pub fn decompose(
    m: &Matrix3x4<f64>,
) -> Option<(Matrix3<f64>, Matrix3<f64>, nalgebra::Vector3<f64>)> {
    let rq = |a: &Matrix3<f64>| {
        // With J the exchange matrix: (J A)^T = Q U gives A = (J U^T J)(J Q^T).
        let j = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0);
        let qr = (j * a).transpose().qr();
        let (q, u) = (qr.q(), qr.r());
        let mut c = j * u.transpose() * j;
        let mut r = j * q.transpose();
        let sign = Matrix3::from_diagonal(&c.diagonal().map(|v| if v < 0.0 { -1.0 } else { 1.0 }));
        c *= sign;
        r = sign * r;
        (c, r)
    };
    let mut a = m.fixed_view::<3, 3>(0, 0).into_owned();
    let mut b = m.column(3).into_owned();
    let (mut c, mut r) = rq(&a);
    if r.determinant() < 0.0 {
        a = -a;
        b = -b;
        (c, r) = rq(&a);
    }
    let k = c[(2, 2)];
    if !(k.abs() > 0.0) {
        return None;
    }
    c /= k;
    let t = c.try_inverse()? * (b / k);
    Some((c, r, t))
}

/// Why the upgrade (eq. 6) is refused.
#[derive(Debug, thiserror::Error)]
pub enum UpgradeError {
    #[error("the self-calibration equations (eq. 6) have no well-conditioned solution from any of the {starts} starts; give a focal length guess (--focal-guess PX) or a hand-eye rotation guess (upgrade.hand_eye_rotation_guess_deg in a --config file)")]
    NoSolution { starts: usize },
    #[error("only {kept} of the {views} registered views agree on one solution of the self-calibration equations (eq. 6), and their motions cannot determine the calibration: {reasons}. Left out as disagreeing with the robot motions: {left_out} (a view tied to the others by few points, or by points on one plane, can sit in a projective frame of its own). Add images that overlap both groups, or views rotating about a second axis")]
    KeptMotionDegenerate {
        kept: usize,
        views: usize,
        left_out: String,
        reasons: String,
    },
    #[error("the robot motions do not match the image motions: {finding}{advice}. Otherwise the images and poses may not be paired in the same order, the angle unit may be wrong (--angle-unit), or the scene may be nearly planar or the views too few with parallax")]
    Inconsistent {
        finding: String,
        /// What to pass, where eq. 6 alone judges (empty where it has none).
        advice: String,
    },
}

impl UpgradeError {
    /// The refusal without its advice: where a second start judges the readings of the pose
    /// file, eq. 6's comparison of them (its residual alone, no camera carried through) is a
    /// finding, not a recommendation.
    pub fn without_advice(self) -> UpgradeError {
        match self {
            UpgradeError::Inconsistent { finding, .. } => UpgradeError::Inconsistent {
                finding,
                advice: String::new(),
            },
            other => other,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::rigid::rigid;
    use nalgebra::{Rotation3, Vector3, Vector4};

    /// The linear step's eigenvector of A^T A against the SVD of the stacked A itself, on
    /// cameras with noise (so that |A x| > 0) and a start far from the truth.
    #[test]
    fn the_linear_step_is_the_stacked_systems_least_squares_solution() {
        let (c, cam_from_hand, b) = setup(20);
        let h = projective_frame();
        let Normalised { nn, bs, .. } = {
            let n: Vec<Matrix3x4<f64>> = b
                .iter()
                .enumerate()
                .map(|(i, bi)| {
                    let p = projective_camera(&c, &cam_from_hand, bi, &h);
                    p.map_with_location(|r, k, v| {
                        v * (1.0 + 1e-3 * ((7 * i + 3 * r + k) as f64).sin())
                    })
                })
                .collect();
            Normalised::new(&n, &b, 640, 480)
        };
        let w: Vec<f64> = (0..nn.len()).map(|i| 1.0 + 0.1 * i as f64).collect();
        let m0 = Matrix3x4::from_fn(|r, k| if r == k { 1.0 } else { 0.1 * (r + k) as f64 });
        let y = linear(&nn, &bs, &w, &m0).expect("a solution");
        // The stacked system, solved by SVD.
        let k = nn.len();
        let mut a = DMatrix::<f64>::zeros(12 * k, 16 + k);
        for i in 0..k {
            let ni = normalised(&nn[i]) * w[i];
            let rhs = m0 * bs[i];
            let rhs = rhs / rhs.norm() * w[i];
            for r in 0..3 {
                for col in 0..4 {
                    for q in 0..4 {
                        a[(12 * i + 4 * r + col, 4 * q + col)] = ni[(r, q)];
                    }
                    a[(12 * i + 4 * r + col, 16 + i)] = -rhs[(r, col)];
                }
            }
        }
        let svd = a.svd(false, true);
        let v_t = svd.v_t.expect("V^T");
        let j = svd.singular_values.imin();
        let want = Matrix4::from_fn(|q, col| v_t[(j, 4 * q + col)]);
        let want = want / want.norm();
        let sign = if y.dot(&want) < 0.0 { -1.0 } else { 1.0 };
        assert!((y * sign - want).norm() < 1e-9, "{y} against {want}");
        // Not a trivial solution: the noise leaves a residual.
        assert!(svd.singular_values[j] > 1e-8);
    }

    #[test]
    fn there_are_24_axis_aligned_rotations() {
        let r = axis_aligned_rotations();
        assert_eq!(r.len(), 24);
        assert!(r
            .iter()
            .all(|m| (m * m.transpose() - Matrix3::identity()).norm() < 1e-12));
    }

    #[test]
    fn rq_recovers_intrinsics_and_pose() {
        let c = Matrix3::new(810.0, 0.7, 321.0, 0.0, 790.0, 243.0, 0.0, 0.0, 1.0);
        let r = *Rotation3::from_scaled_axis(Vector3::new(0.3, -1.2, 0.4)).matrix();
        let t = Vector3::new(10.0, -50.0, 300.0);
        let mut m = Matrix3x4::zeros();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(c * r));
        m.set_column(3, &(c * t));
        for scale in [2.5, -0.01] {
            let (c2, r2, t2) = decompose(&(m * scale)).unwrap();
            assert!(
                (c2 - c).norm() < 1e-9 && (r2 - r).norm() < 1e-12 && (t2 - t).norm() < 1e-9,
                "{scale}"
            );
        }
    }

    /// A metric setup: intrinsics, cam_from_hand, and the hand motions B_1i of `views` poses.
    fn setup(views: usize) -> (Matrix3<f64>, Rigid, Vec<Rigid>) {
        let c = Matrix3::new(800.0, 0.0, 323.0, 0.0, 795.0, 237.0, 0.0, 0.0, 1.0);
        let cam_from_hand = rigid(
            Rotation3::from_scaled_axis(Vector3::new(0.2, -0.3, 1.4)),
            Vector3::new(40.0, -60.0, 80.0),
        );
        let base_from_hand: Vec<Rigid> = (0..views)
            .map(|i| {
                let f = i as f64;
                rigid(
                    Rotation3::from_scaled_axis(Vector3::new(
                        0.3 * (f * 0.9).sin(),
                        0.25 * (f * 1.3).cos(),
                        0.4 * (f * 0.5).sin(),
                    )),
                    Vector3::new(
                        500.0 + 40.0 * f,
                        30.0 * (f * 0.7).sin(),
                        400.0 + 25.0 * f.cos(),
                    ),
                )
            })
            .collect();
        let b = base_from_hand
            .iter()
            .map(|p| p.inverse() * base_from_hand[0])
            .collect();
        (c, cam_from_hand, b)
    }

    /// The projective frame the tests' cameras are put in: N_i = M_i H.
    fn projective_frame() -> Matrix4<f64> {
        Matrix4::new(
            1.0, 0.2, -0.1, 30.0, 0.05, 0.9, 0.3, -20.0, -0.2, 0.1, 1.1, 10.0, 1e-4, -2e-4, 3e-4,
            1.0,
        )
    }

    /// The projective camera N_i = M_i H of motion `b` (Y_1 = H^-1), unit norm.
    fn projective_camera(
        c: &Matrix3<f64>,
        cam_from_hand: &Rigid,
        b: &Rigid,
        h: &Matrix4<f64>,
    ) -> Matrix3x4<f64> {
        let m = c
            * (cam_from_hand * b)
                .to_homogeneous()
                .fixed_view::<3, 4>(0, 0)
                .into_owned();
        let p = m * h;
        p / p.norm()
    }

    /// A projective frame other than `h`: views resected into it reproject as well, but do not
    /// agree with the robot motions under h's Y_1.
    fn another_frame(h: &Matrix4<f64>) -> Matrix4<f64> {
        h * Matrix4::new(
            1.0, 0.05, 0.0, 15.0, -0.03, 1.0, 0.02, -8.0, 0.01, 0.0, 0.95, 5.0, 2e-4, 1e-4, -1e-4,
            1.0,
        )
    }

    /// The projective cameras of motions `b` in frame `h`, the views `off` in `other` instead.
    fn cameras_in_frames(
        (c, cam_from_hand): (&Matrix3<f64>, &Rigid),
        b: &[Rigid],
        (h, other): (&Matrix4<f64>, &Matrix4<f64>),
        off: &[usize],
    ) -> Vec<Matrix3x4<f64>> {
        b.iter()
            .enumerate()
            .map(|(i, bi)| {
                let frame = if off.contains(&i) { other } else { h };
                projective_camera(c, cam_from_hand, bi, frame)
            })
            .collect()
    }

    /// [`solve_robust`] leaves out exactly `expected` and recovers the camera and hand-eye.
    fn assert_leaves_out(
        n: &[Matrix3x4<f64>],
        b: &[Rigid],
        weights: &[f64],
        ties: &[Vec<usize>],
        expected: &[usize],
        c: &Matrix3<f64>,
        cam_from_hand: &Rigid,
    ) {
        let sol =
            solve_robust(n, b, weights, ties, 0, 640, 480, &UpgradeOptions::default()).unwrap();
        let mut out: Vec<usize> = sol.outliers.iter().map(|o| o.0).collect();
        out.sort_unstable();
        assert_eq!(out, expected, "{:?}", sol.outliers);
        let (c2, r2, t2) = decompose(&(n[0] * sol.solution.y)).unwrap();
        assert!((c2 - c).norm() / c.norm() < 1e-6, "{c2}");
        assert!((r2 - cam_from_hand.rotation.to_rotation_matrix().into_inner()).norm() < 1e-6);
        assert!(
            (t2 - cam_from_hand.translation.vector).norm() < 1e-4,
            "{t2}"
        );
    }

    /// Five of twelve views resected into another projective frame (a group of views glued to
    /// the rest by too few points, so also seen on fewer points): together they pull a solution
    /// on every view, and more than a third of the views must go. The trimmed solution finds
    /// the seven that agree.
    #[test]
    fn a_large_minority_of_wrong_views_is_left_out() {
        let (c, cam_from_hand, b) = setup(12);
        let h = projective_frame();
        let wrong = another_frame(&h);
        // The cameras with the views `off` in the wrong frame.
        let cameras_with =
            |off: &[usize]| cameras_in_frames((&c, &cam_from_hand), &b, (&h, &wrong), off);
        let bad = [3usize, 5, 8, 9, 11];
        let n = cameras_with(&bad);
        let counts: Vec<usize> = (0..n.len())
            .map(|i| {
                if bad.contains(&i) {
                    60 + 40 * i
                } else {
                    900 + 100 * i
                }
            })
            .collect();
        let weights = observation_weights(&counts);
        // Every pair of views shares as many points: the ties tell nothing here.
        let ties = vec![vec![100usize; n.len()]; n.len()];
        assert_leaves_out(&n, &b, &weights, &ties, &bad, &c, &cam_from_hand);
        // Where the views that agree are no majority, no more than the minority is left out.
        let most_bad = [1usize, 2, 3, 5, 8, 9, 11];
        let n = cameras_with(&most_bad);
        let sol = solve_robust(
            &n,
            &b,
            &weights,
            &ties,
            0,
            640,
            480,
            &UpgradeOptions::default(),
        )
        .unwrap();
        assert!(
            sol.outliers.len() <= max_outlier_views(12),
            "{:?}",
            sol.outliers
        );
        assert_eq!(max_outlier_views(12), 5);
        assert_eq!(max_outlier_views(15), 7);
    }

    /// A group of views in a projective frame of its own (tied to the rest by few points) and
    /// better observed than the views in the reference's frame: it fills the best-observed
    /// start and pulls the start on every view, so only the start grown by ties from the
    /// reference finds the views that agree.
    #[test]
    fn a_well_observed_group_in_a_frame_of_its_own_is_left_out() {
        let (c, cam_from_hand, b) = setup(12);
        let h = projective_frame();
        let own = another_frame(&h);
        let group = [1usize, 4, 6, 7, 10];
        let n = cameras_in_frames((&c, &cam_from_hand), &b, (&h, &own), &group);
        let counts: Vec<usize> = (0..n.len())
            .map(|i| {
                if group.contains(&i) {
                    2000 + 10 * i
                } else {
                    600 + 10 * i
                }
            })
            .collect();
        let weights = observation_weights(&counts);
        // Views share 300 points within their frame's group, 5 across.
        let ties: Vec<Vec<usize>> = (0..n.len())
            .map(|i| {
                (0..n.len())
                    .map(|j| {
                        if group.contains(&i) == group.contains(&j) {
                            300
                        } else {
                            5
                        }
                    })
                    .collect()
            })
            .collect();
        assert_leaves_out(&n, &b, &weights, &ties, &group, &c, &cam_from_hand);
    }

    /// Noise-free projective cameras of a known metric setup, in a random projective frame.
    #[test]
    fn noise_free_upgrade_recovers_c_and_x() {
        let (c, cam_from_hand, b) = setup(8);
        let h = projective_frame();
        // N_i = M_i H, so Y_1 = H^-1.
        let n: Vec<Matrix3x4<f64>> = b
            .iter()
            .map(|bi| projective_camera(&c, &cam_from_hand, bi, &h))
            .collect();
        let sol = solve(
            &n,
            &b,
            &vec![1.0; n.len()],
            0,
            640,
            480,
            &UpgradeOptions::default(),
        )
        .unwrap();
        let m = n[0] * sol.y;
        let (c2, r2, t2) = decompose(&m).unwrap();
        assert!((c2 - c).norm() / c.norm() < 1e-6, "{c2}");
        assert!((r2 - cam_from_hand.rotation.to_rotation_matrix().into_inner()).norm() < 1e-6);
        assert!(
            (t2 - cam_from_hand.translation.vector).norm() / 100.0 < 1e-6,
            "{t2}"
        );
        // Metric points: P = Y^-1 S are in the hand_1 frame.
        let p = Vector4::new(100.0, 50.0, 900.0, 1.0);
        let s = h.try_inverse().unwrap() * p;
        let back = sol.y.try_inverse().unwrap() * s;
        assert!((back.xyz() / back.w - p.xyz()).norm() < 1e-5);
    }
}
