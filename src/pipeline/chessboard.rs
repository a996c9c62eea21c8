//! Stage `chessboard`: the board's inner corners in every image (findChessboardCornersSB,
//! sub-pixel), in parallel over images with OpenCV at one thread. Images without the whole
//! board are listed, not dropped silently. Artifact: `corners.json`.

use opencv::prelude::*;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::classical::{corners, Board};
use crate::features::{decode_gray, FeatureError};
use crate::options::Config;
use crate::runner::{JsonArtifact, Stage, StageContext, Workspace};
use crate::Error;

use super::poses::PosesArtifact;

/// The stage's [`CornersArtifact`] (JSON), as the stages after it read it.
pub const CORNERS: JsonArtifact<CornersArtifact> = JsonArtifact::new("chessboard", CORNERS_FILE);

pub const CORNERS_FILE: &str = "corners.json";

pub use crate::classical::corners::ImageCorners;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CornersArtifact {
    pub board: Board,
    pub width: u32,
    pub height: u32,
    pub images: Vec<ImageCorners>,
    pub found: usize,
}

pub struct ChessboardStage;

/// What the chessboard stage reads of the configuration: the board.
#[derive(Debug, Clone, Serialize)]
pub struct ChessboardStageOptions {
    #[serde(rename = "classical.board")]
    pub board: Option<String>,
    #[serde(rename = "classical.square_mm")]
    pub square_mm: Option<f64>,
}

impl Stage for ChessboardStage {
    type Config = Config;
    type Options = ChessboardStageOptions;
    type Error = Error;
    fn name(&self) -> &'static str {
        "chessboard"
    }
    fn code(&self) -> &'static str {
        super::code_of(file!())
    }
    fn about(&self) -> &'static str {
        "the board's corners in every image"
    }
    fn upstream(&self) -> &'static [&'static str] {
        &["poses"]
    }
    fn options(&self, config: &Config) -> ChessboardStageOptions {
        ChessboardStageOptions {
            board: config.classical.board.clone(),
            square_mm: config.classical.square_mm,
        }
    }
    fn run(
        &self,
        ctx: &mut StageContext<ChessboardStageOptions>,
    ) -> Result<serde_json::Value, Error> {
        let board = Board::from_options(ctx.options.board.as_deref(), ctx.options.square_mm)?;
        let poses: PosesArtifact = ctx.ws.read(&super::poses::POSES)?;
        let bar = ctx.bar("chessboard", "images", poses.frames.len() as u64);
        let results: Vec<Result<(ImageCorners, (u32, u32)), Error>> = poses
            .frames
            .par_iter()
            .map(|frame| {
                let path = poses.images_dir.join(&frame.image);
                let bytes = std::fs::read(&path).map_err(|e| FeatureError::Read {
                    path: path.clone(),
                    message: e.to_string(),
                })?;
                let gray = decode_gray(&frame.image, &bytes)?;
                let size = (gray.cols() as u32, gray.rows() as u32);
                let c = corners::detect(&gray, &board)?;
                bar.inc(1);
                Ok((
                    ImageCorners {
                        image: frame.image.clone(),
                        corners: c,
                    },
                    size,
                ))
            })
            .collect();
        bar.finish();
        let mut images = Vec::with_capacity(results.len());
        let mut size = (0, 0);
        for r in results {
            let (c, s) = r?;
            size = s;
            images.push(c);
        }
        let found = images.iter().filter(|c| c.corners.is_some()).count();
        let art = CornersArtifact {
            board,
            width: size.0,
            height: size.1,
            images,
            found,
        };
        ctx.write_json(CORNERS_FILE, &art)?;
        Ok(serde_json::json!({ "images": art.images.len(), "found": found }))
    }
    fn verify(&self, ws: &Workspace) -> Result<Vec<String>, Error> {
        let a: CornersArtifact = ws.read(&CORNERS)?;
        let missing: Vec<&str> = a
            .images
            .iter()
            .filter(|c| c.corners.is_none())
            .map(|c| c.image.as_str())
            .collect();
        let mut lines = vec![format!(
            "board {}x{} found in {} of {} images",
            a.board.cols,
            a.board.rows,
            a.found,
            a.images.len()
        )];
        if !missing.is_empty() {
            lines.push(format!("not found in: {}", missing.join(", ")));
        }
        Ok(lines)
    }
}
