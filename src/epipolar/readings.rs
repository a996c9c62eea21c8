//! Which reading of the pose file the epipolar start holds, and advice only from a solved
//! alternative.
//!
//! A start is accepted where it is a real camera and explains the pairs' correspondences: its
//! median Sampson error within `max_median_sampson_px`, the threshold the matches were
//! verified at (their fundamental matrices hold them within it, so a camera and hand-eye that
//! explain the scene do too; motions read the wrong way round leave them tens of pixels off).
//! Where the poses as given give no accepted start, the other direction is solved in turn; only
//! where it gives one is it recommended, with both figures. Where neither does, the refusal
//! says so, and recommends nothing.

use crate::geometry::Rigid;
use crate::tracks::Track;

use super::{estimate, pairs_from_tracks, EpipolarOptions, EpipolarStart};

/// One reading of the pose file: its name (as `--pose-direction` spells it) and the poses it
/// gives, base_from_hand per image.
pub struct Reading<'a> {
    pub name: &'a str,
    pub base_from_hand: &'a [Rigid],
}

/// What a reading's start found, in words, and whether it is accepted.
fn judged(
    reading: &Reading,
    tracks: &[Track],
    size: (u32, u32),
    o: &EpipolarOptions,
) -> (Option<EpipolarStart>, String) {
    let pairs = pairs_from_tracks(tracks, reading.base_from_hand, o);
    match estimate(&pairs, size.0, size.1, o) {
        Err(e) => (None, e.to_string()),
        Ok(start) => {
            let c = &start.intrinsics;
            let words = format!(
                "alpha_u {:.1}, alpha_v {:.1}, principal point ({:.1}, {:.1}) px, the {} pairs' correspondences at a median Sampson error of {:.2} px",
                c.alpha_u, c.alpha_v, c.u0, c.v0, start.pairs, start.median_px
            );
            if start.median_px <= o.max_median_sampson_px {
                (Some(start), words)
            } else {
                (
                    None,
                    format!(
                        "{words}, which does not explain them (a start must, within {:.2} px, the threshold they were verified at)",
                        o.max_median_sampson_px
                    ),
                )
            }
        }
    }
}

/// The start from the poses as `given`, or why there is none: with advice to read them as
/// `other` only where that reading gives an accepted start and `given` does not.
pub fn start_from_readings(
    given: &Reading,
    other: &Reading,
    tracks: &[Track],
    size: (u32, u32),
    o: &EpipolarOptions,
) -> Result<EpipolarStart, String> {
    let (start, given_words) = judged(given, tracks, size, o);
    if let Some(start) = start {
        return Ok(start);
    }
    let (alternative, other_words) = judged(other, tracks, size, o);
    Err(match alternative {
        Some(_) => format!(
            "read as given ({}): {given_words}; read as {}: {other_words}, a calibration start: pass --pose-direction {}",
            given.name, other.name, other.name
        ),
        None => format!(
            "read as given ({}): {given_words}; read as {}: {other_words}; neither reading gives a start, so no other reading is recommended",
            given.name, other.name
        ),
    })
}
