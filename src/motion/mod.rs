//! The motion check: is the hand-eye / self-calibration solution unique for these motions?
//!
//! The paper (section 4.1) shows eq. 6, N1 Y1 B1i = lambda_i Ni Y1, has a unique solution for Y1
//! when (a) at least two motions B1i have non-parallel rotation axes and (b) at least one motion
//! has a translation that is not orthogonal to its rotation axis. With
//! `B1i = hand_i_from_hand_1 = (base_from_hand_i)^-1 base_from_hand_1` (docs/conventions.md), each
//! motion is a rotation by theta_i about the unit axis n_i plus a translation t_i; we measure:
//! - theta_i, and the angle between every two axes (as lines: 0..90 deg);
//! - |t_i . n_i| / |t_i|, how much of the translation runs along the axis;
//! - the singular values of the stacked unit axes (divided by sqrt of their count): the second
//!   one is near zero when all axes are parallel, the third when they lie in one plane.
//!
//! A condition that holds only barely gives a solution with large uncertainty: thresholds for
//! "weak" warn of it, thresholds for "fail" refuse it.

use nalgebra::{DMatrix, Vector3};
use serde::{Deserialize, Serialize};

use crate::geometry::Rigid;

/// Thresholds of the motion check.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MotionOptions {
    /// Motions that rotate less than this have no reliable axis and are left out of the axis tests.
    pub min_rotation_deg: f64,
    /// The largest angle between two axes must reach this, or the check fails.
    pub fail_axis_angle_deg: f64,
    /// ... and this, or the check is weak.
    pub weak_axis_angle_deg: f64,
    /// The largest |t.n|/|t| must reach this, or the check fails.
    pub fail_axial_ratio: f64,
    /// ... and this, or the check is weak.
    pub weak_axial_ratio: f64,
}

impl Default for MotionOptions {
    fn default() -> Self {
        MotionOptions {
            min_rotation_deg: 1.0,
            fail_axis_angle_deg: 1.0,
            weak_axis_angle_deg: 10.0,
            fail_axial_ratio: 0.01,
            weak_axial_ratio: 0.05,
        }
    }
}

impl MotionOptions {
    pub fn validate(&self) -> Result<(), String> {
        let angles = [
            self.min_rotation_deg,
            self.fail_axis_angle_deg,
            self.weak_axis_angle_deg,
        ];
        if angles.iter().any(|a| !(0.0..=90.0).contains(a)) {
            return Err("motion angle thresholds must lie in [0, 90] degrees".into());
        }
        if !(0.0..=1.0).contains(&self.fail_axial_ratio)
            || !(0.0..=1.0).contains(&self.weak_axial_ratio)
        {
            return Err("motion axial-ratio thresholds must lie in [0, 1]".into());
        }
        if self.fail_axis_angle_deg > self.weak_axis_angle_deg
            || self.fail_axial_ratio > self.weak_axial_ratio
        {
            return Err("each motion `fail_` threshold must not exceed its `weak_` twin".into());
        }
        Ok(())
    }
}

/// The figures of one motion B_1i.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionFigures {
    /// Index i of the second position (0-based image index); the first is image 0.
    pub index: usize,
    pub rotation_deg: f64,
    /// Unit rotation axis in hand_1 coordinates (zero for a pure translation).
    pub axis: [f64; 3],
    pub translation_mm: f64,
    /// |t . n|, the translation along the axis, mm.
    pub axial_mm: f64,
    /// |t . n| / |t|.
    pub axial_ratio: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    Pass,
    Weak,
    Fail,
}

/// The motion check's report: per-motion figures, the overall ones, and the verdict.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MotionReport {
    pub motions: Vec<MotionFigures>,
    /// Motions that rotate by at least `min_rotation_deg`.
    pub rotating_motions: usize,
    /// The largest angle between two rotation axes, degrees, and the motions (indices) it is between.
    pub max_axis_angle_deg: f64,
    pub max_axis_angle_pair: Option<(usize, usize)>,
    /// Singular values of the stacked unit axes / sqrt(count), descending.
    pub axis_singular_values: [f64; 3],
    /// The largest |t.n|/|t| over the rotating motions, and its motion.
    pub max_axial_ratio: f64,
    pub max_axial_motion: Option<usize>,
    pub verdict: Verdict,
    /// Why the verdict is not a pass, one sentence each.
    pub reasons: Vec<String>,
}

/// B_1i = (base_from_hand_i)^-1 base_from_hand_1 for every i (B_11 = I included at index 0).
pub fn relative_motions(base_from_hand: &[Rigid]) -> Vec<Rigid> {
    let Some(first) = base_from_hand.first() else {
        return Vec::new();
    };
    base_from_hand.iter().map(|p| p.inverse() * first).collect()
}

/// Runs the check on the hand poses of a sequence (base_from_hand, one per image).
pub fn check(base_from_hand: &[Rigid], options: &MotionOptions) -> MotionReport {
    let motions: Vec<MotionFigures> = relative_motions(base_from_hand)
        .iter()
        .enumerate()
        .skip(1)
        .map(|(index, b)| figures(index, b))
        .collect();
    let rotating: Vec<&MotionFigures> = motions
        .iter()
        .filter(|m| m.rotation_deg >= options.min_rotation_deg)
        .collect();

    let mut max_axis_angle_deg: f64 = 0.0;
    let mut max_axis_angle_pair = None;
    for (a, ma) in rotating.iter().enumerate() {
        for mb in &rotating[a + 1..] {
            let cos = Vector3::from(ma.axis)
                .dot(&Vector3::from(mb.axis))
                .abs()
                .min(1.0);
            let angle = cos.acos().to_degrees();
            if angle > max_axis_angle_deg {
                max_axis_angle_deg = angle;
                max_axis_angle_pair = Some((ma.index, mb.index));
            }
        }
    }

    let mut axis_singular_values = [0.0; 3];
    if !rotating.is_empty() {
        let stacked = DMatrix::from_fn(rotating.len(), 3, |r, c| rotating[r].axis[c]);
        let mut sv: Vec<f64> = stacked.singular_values().iter().copied().collect();
        sv.sort_by(|a, b| b.total_cmp(a));
        let scale = (rotating.len() as f64).sqrt();
        for (k, v) in sv.iter().take(3).enumerate() {
            axis_singular_values[k] = v / scale;
        }
    }

    let (max_axial_ratio, max_axial_motion) = rotating
        .iter()
        .map(|m| (m.axial_ratio, Some(m.index)))
        .fold(
            (0.0, None),
            |best, cur| if cur.0 > best.0 { cur } else { best },
        );

    let mut fail = Vec::new();
    let mut weak = Vec::new();
    if rotating.len() < 2 {
        fail.push(format!(
            "{} motion(s) rotate by {} deg or more; the solution needs two with non-parallel axes",
            rotating.len(),
            options.min_rotation_deg
        ));
    } else if max_axis_angle_deg < options.fail_axis_angle_deg {
        fail.push(format!(
            "all rotation axes are parallel (largest angle between two {max_axis_angle_deg:.2} deg, below {} deg): rotate the hand about a second axis",
            options.fail_axis_angle_deg
        ));
    } else if max_axis_angle_deg < options.weak_axis_angle_deg {
        weak.push(format!(
            "the rotation axes are nearly parallel (largest angle between two {max_axis_angle_deg:.2} deg, below {} deg)",
            options.weak_axis_angle_deg
        ));
    }
    if !rotating.is_empty() {
        if max_axial_ratio < options.fail_axial_ratio {
            fail.push(format!(
                "every translation is orthogonal to its rotation axis (largest |t.n|/|t| {max_axial_ratio:.4}, below {}): translate along a rotation axis too",
                options.fail_axial_ratio
            ));
        } else if max_axial_ratio < options.weak_axial_ratio {
            weak.push(format!(
                "the translations are nearly orthogonal to their rotation axes (largest |t.n|/|t| {max_axial_ratio:.4}, below {})",
                options.weak_axial_ratio
            ));
        }
    }
    let (verdict, reasons) = if !fail.is_empty() {
        (Verdict::Fail, fail.into_iter().chain(weak).collect())
    } else if !weak.is_empty() {
        (Verdict::Weak, weak)
    } else {
        (Verdict::Pass, Vec::new())
    };
    MotionReport {
        rotating_motions: rotating.len(),
        motions,
        max_axis_angle_deg,
        max_axis_angle_pair,
        axis_singular_values,
        max_axial_ratio,
        max_axial_motion,
        verdict,
        reasons,
    }
}

fn figures(index: usize, b: &Rigid) -> MotionFigures {
    let axis_angle = b.rotation.scaled_axis();
    let angle = axis_angle.norm();
    let axis = if angle > 1e-12 {
        axis_angle / angle
    } else {
        Vector3::zeros()
    };
    let t = b.translation.vector;
    let tn = t.norm();
    let axial = t.dot(&axis).abs();
    MotionFigures {
        index,
        rotation_deg: angle.to_degrees(),
        axis: [axis.x, axis.y, axis.z],
        translation_mm: tn,
        axial_mm: axial,
        axial_ratio: if tn > 1e-9 { axial / tn } else { 0.0 },
    }
}

impl MotionReport {
    /// A per-motion table, CSV with a header, for spreadsheets and plots.
    pub fn to_csv(&self) -> String {
        let mut s = String::from(
            "index,rotation_deg,axis_x,axis_y,axis_z,translation_mm,axial_mm,axial_ratio\n",
        );
        for m in &self.motions {
            s.push_str(&format!(
                "{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6}\n",
                m.index,
                m.rotation_deg,
                m.axis[0],
                m.axis[1],
                m.axis[2],
                m.translation_mm,
                m.axial_mm,
                m.axial_ratio
            ));
        }
        s
    }

    /// A few lines for the terminal.
    pub fn summary(&self) -> String {
        let mut s = format!(
            "motion check: {} over {} motions ({} rotating); largest angle between axes {:.2} deg; largest |t.n|/|t| {:.3}; axis singular values {:.3} {:.3} {:.3}",
            match self.verdict {
                Verdict::Pass => "PASS",
                Verdict::Weak => "WEAK",
                Verdict::Fail => "FAIL",
            },
            self.motions.len(),
            self.rotating_motions,
            self.max_axis_angle_deg,
            self.max_axial_ratio,
            self.axis_singular_values[0],
            self.axis_singular_values[1],
            self.axis_singular_values[2],
        );
        for r in &self.reasons {
            s.push_str("\n  - ");
            s.push_str(r);
        }
        s
    }
}
