//! Synthetic eye-in-hand sequences with ground truth (tools/render).
