//! Stage `motion`: the motion check of section 4.1 on the relative motions B_1i.

use crate::geometry::Rigid;
use crate::motion::{self, MotionReport, Verdict};
use crate::options::Config;
use crate::runner::{JsonArtifact, Stage, StageContext, Workspace};
use crate::Error;

use super::poses::PosesArtifact;

/// The stage's JSON artifact.
pub const MOTION: JsonArtifact<crate::motion::MotionReport> =
    JsonArtifact::new("motion", MOTION_FILE);

pub const MOTION_FILE: &str = "motion.json";
pub const MOTION_CSV: &str = "motion.csv";

pub struct MotionStage;

impl Stage for MotionStage {
    type Config = Config;
    type Options = crate::motion::MotionOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "motion"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "check that the hand motions determine the calibration (section 4.1)"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn options(&self, config: &Config) -> crate::motion::MotionOptions {
        config.motion.clone()
    }
    fn run(
        &self,
        ctx: &mut StageContext<crate::motion::MotionOptions>,
    ) -> Result<serde_json::Value, Error> {
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let hand: Vec<Rigid> = poses.frames.iter().map(|f| f.base_from_hand).collect();
        let report = motion::check(&hand, ctx.options);
        ctx.write(MOTION_CSV, report.to_csv().as_bytes())?;
        ctx.write_json(MOTION_FILE, &report)?;
        Ok(serde_json::json!({
            "motions": report.motions.len(),
            "verdict": report.verdict,
            "max_axis_angle_deg": report.max_axis_angle_deg,
            "max_axial_ratio": report.max_axial_ratio,
        }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let report: MotionReport = ws.read(&MOTION)?;
        match report.verdict {
            Verdict::Fail => Err(Error::DegenerateMotion {
                summary: report.summary(),
            }),
            Verdict::Weak => Ok(vec![format!(
                "warning: the motions determine the calibration only weakly; expect large uncertainties.\n{}",
                report.summary()
            )]),
            Verdict::Pass => Ok(vec![report.summary()]),
        }
    }
}
