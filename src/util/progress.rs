//! Progress of long stages, as the library reports it: a stage asks for a bar (per image, per
//! pair, per view) and advances it; the front end decides how to show it (the CLI draws
//! indicatif bars on a terminal and nothing otherwise). The library never prints.

/// One bar: advanced by the stage's workers, from any thread.
pub trait Bar: Send + Sync {
    fn inc(&self, n: u64);
    /// A short status, e.g. the cost of the last bundle adjustment iteration.
    fn message(&self, text: String);
    fn finish(&self);
}

/// Where bars come from.
pub trait Progress: Send + Sync {
    /// A bar for `total` units of `what` (e.g. "images") in `stage`.
    fn bar(&self, stage: &str, what: &str, total: u64) -> Box<dyn Bar>;
}

/// No progress shown (tests, benchmarks, the library's default).
pub struct Silent;

struct NoBar;

impl Bar for NoBar {
    fn inc(&self, _: u64) {}
    fn message(&self, _: String) {}
    fn finish(&self) {}
}

impl Progress for Silent {
    fn bar(&self, _: &str, _: &str, _: u64) -> Box<dyn Bar> {
        Box::new(NoBar)
    }
}
