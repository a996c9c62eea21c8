//! The comparison as Markdown: the intrinsics (the paper's Table 1), the board's verdict on
//! each camera model, the hand-eye transforms, the errors against the truth, the hold-out.

use super::{CompareArtifact, RowKind};

/// The tables in Markdown (also what the terminal shows).
pub fn markdown(a: &CompareArtifact) -> String {
    let mut s = String::new();
    intrinsics_table(&mut s, a);
    board_check_table(&mut s, a);
    hand_eye_table(&mut s, a);
    truth_error_table(&mut s, a);
    holdout_table(&mut s, a);
    for n in &a.notes {
        s.push_str(&format!("\n{n}\n"));
    }
    s
}

/// The intrinsics table, with a caution where calibrateCameraRO has a row.
fn intrinsics_table(s: &mut String, a: &CompareArtifact) {
    s.push_str("## Intrinsics (the paper's Table 1)\n\n");
    s.push_str("| method | views | alpha_u | alpha_v | alpha_u/alpha_v | r | u0 | v0 | k1 | k2 | RMS (px) |\n");
    s.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
    for r in a.rows.iter().filter(|r| r.intrinsics.is_some()) {
        let c = r.intrinsics.as_ref();
        let sd = r.intrinsics_std.as_ref();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            r.label,
            r.views.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
            with_std(c.map(|c| c.alpha_u), sd.map(|s| s.alpha_u), 2),
            with_std(c.map(|c| c.alpha_v), sd.map(|s| s.alpha_v), 2),
            opt(c.map(|c| c.alpha_u / c.alpha_v), 4),
            with_std(c.map(|c| c.skew), sd.map(|s| s.skew), 2),
            with_std(c.map(|c| c.u0), sd.map(|s| s.u0), 2),
            with_std(c.map(|c| c.v0), sd.map(|s| s.v0), 2),
            opt(r.distortion.map(|d| d.k1), 4),
            opt(r.distortion.map(|d| d.k2), 4),
            opt(r.rms_px, 3),
        ));
    }
    if a.rows
        .iter()
        .any(|r| r.label.starts_with("calibrateCameraRO"))
    {
        s.push_str("\ncalibrateCameraRO frees the board's points but three; its aspect ratio can trade against the board's row spacing where the views do not tell them apart: read its row as how far the board is from its specification, not as a reference.\n");
    }
}

/// The board's residuals under each row's camera model, where any row has them.
fn board_check_table(s: &mut String, a: &CompareArtifact) {
    if a.rows.iter().any(|r| r.board_check.is_some()) {
        s.push_str("\n## The chessboard's corners under each camera model\n\n");
        s.push_str("Intrinsics and distortion held as the row gives them, every board pose refitted; a subset's row is judged on all views, most of which it did not see.\n\n");
        s.push_str("| method | corners | median (px) | RMS (px) | 90% (px) | max (px) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for r in a.rows.iter() {
            let Some(b) = &r.board_check else { continue };
            s.push_str(&format!(
                "| {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |\n",
                r.label, b.count, b.median_px, b.rms_px, b.p90_px, b.max_px
            ));
        }
    }
}

/// The hand-eye table: each row's hand_from_cam and its differences from the others.
fn hand_eye_table(s: &mut String, a: &CompareArtifact) {
    s.push_str("\n## Hand-eye (hand_from_cam)\n\n");
    s.push_str("| method | rotation vector (deg) | translation (mm) | vs armcal: rotation (deg), translation (mm) | image-centre ray vs armcal's (deg) | vs joint fit: rotation (deg), translation (mm) |\n");
    s.push_str("| --- | --- | --- | ---: | ---: | ---: |\n");
    for r in a.rows.iter().filter(|r| r.hand_from_cam.is_some()) {
        let Some(h) = r.hand_from_cam.map(|m| m.to_rigid()) else {
            continue;
        };
        let v = h.rotation.scaled_axis().map(f64::to_degrees);
        let t = h.translation.vector;
        let pair = |d: Option<[f64; 2]>| match d {
            Some(d) => format!("{:.3}, {:.2}", d[0], d[1]),
            None => "-".into(),
        };
        let std = r
            .hand_eye_rotation_std_deg
            .map(|s| format!(" (+- {s:.3})"))
            .unwrap_or_default();
        s.push_str(&format!(
            "| {} | ({:.3}, {:.3}, {:.3}){} | ({:.2}, {:.2}, {:.2}) | {} | {} | {} |\n",
            r.label,
            v.x,
            v.y,
            v.z,
            std,
            t.x,
            t.y,
            t.z,
            pair(r.vs_armcal),
            opt(r.centre_ray_vs_armcal_deg, 3),
            pair(r.vs_joint)
        ));
    }
}

/// Each row's errors against the ground truth, where there is one.
fn truth_error_table(s: &mut String, a: &CompareArtifact) {
    if a.ground_truth.is_some() {
        s.push_str("\n## Errors against the ground truth\n\n");
        s.push_str("| method | alpha_u (%) | alpha_v (%) | principal point (px) | hand-eye rotation (deg) | hand-eye translation (mm) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: |\n");
        for r in a.rows.iter().filter(|r| r.kind != RowKind::Truth) {
            let Some(e) = &r.truth_error else { continue };
            s.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                r.label,
                opt(e.focal_pct.map(|f| f[0]), 3),
                opt(e.focal_pct.map(|f| f[1]), 3),
                opt(e.principal_point_px, 2),
                opt(e.rotation_deg, 3),
                opt(e.translation_mm, 2),
            ));
        }
    }
}

/// The hold-out predictions, where any method made them.
fn holdout_table(s: &mut String, a: &CompareArtifact) {
    if !a.holdout.is_empty() {
        s.push_str(&format!(
            "\n## Hold-out: every {}th image predicted from its robot pose\n\n",
            a.holdout_every
        ));
        s.push_str("| method | fitted on | predicted | fit RMS (px) | predictions | median (px) | RMS (px) | 90% (px) |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
        for h in &a.holdout {
            s.push_str(&format!(
                "| {} | {} | {} | {:.3} | {} | {:.3} | {:.3} | {:.3} |\n",
                h.method,
                h.train_views,
                h.test_views,
                h.fit_rms_px,
                h.prediction.count,
                h.prediction.median_px,
                h.prediction.rms_px,
                h.prediction.p90_px
            ));
        }
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(x) if x.is_finite() => format!("{x:.digits$}"),
        _ => "-".into(),
    }
}

fn with_std(v: Option<f64>, s: Option<f64>, digits: usize) -> String {
    match (v, s) {
        (Some(v), Some(s)) if s > 0.0 => format!("{v:.digits$} +- {s:.digits$}"),
        (v, _) => opt(v, digits),
    }
}
