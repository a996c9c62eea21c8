//! Typed handles of artifacts: a JSON file ([`JsonArtifact`]) or an .npy table
//! ([`NpyArtifact`]) of a stage's folder. Each stage declares its own beside its code.

/// A stage's JSON artifact as a typed handle: the stage that writes it, its file, and the
/// type it parses to, so that a read names neither by a string of its own nor a type by hand
/// (the pipeline's table of them: `pipeline::artifacts`).
pub struct JsonArtifact<T> {
    pub stage: &'static str,
    pub file: &'static str,
    kind: std::marker::PhantomData<fn() -> T>,
}

impl<T> JsonArtifact<T> {
    pub const fn new(stage: &'static str, file: &'static str) -> Self {
        JsonArtifact {
            stage,
            file,
            kind: std::marker::PhantomData,
        }
    }
}

/// A stage's 2-D .npy artifact as a typed handle: the stage that writes it, its file, its
/// element type and its column count (a file of another shape is a parse error).
pub struct NpyArtifact<T> {
    pub stage: &'static str,
    pub file: &'static str,
    pub cols: usize,
    kind: std::marker::PhantomData<fn() -> T>,
}

impl<T> NpyArtifact<T> {
    pub const fn new(stage: &'static str, file: &'static str, cols: usize) -> Self {
        NpyArtifact {
            stage,
            file,
            cols,
            kind: std::marker::PhantomData,
        }
    }
}
