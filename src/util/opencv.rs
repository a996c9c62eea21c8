//! OpenCV's thread pool, set once per process.
//!
//! armcal parallelises over images (rayon), so each OpenCV call must run on one thread; OpenCV's
//! own `parallel_for_` inside a rayon task only oversubscribes the cores. OpenCV's thread count is
//! process-global, and `cv::setNumThreads` while another thread is inside a `parallel_for_` (SIFT's
//! pyramid, say) corrupts its pool: a SIGSEGV in CI when two tests ran feature stages at once, and a
//! livelock in a stress test. So the count is set to one, once, before armcal's first OpenCV call,
//! and never changed back. A program that wants OpenCV threads for its own calls may set them
//! afterwards, outside armcal's calls.

use std::sync::Once;

static SERIAL: Once = Once::new();

/// Puts OpenCV in single-threaded mode on the first call; later calls return at once. Every
/// armcal function that enters OpenCV calls this first.
pub fn serial() {
    SERIAL.call_once(|| {
        // An error here leaves OpenCV's default pool: slower, never wrong.
        let _ = opencv::core::set_num_threads(1);
    });
}
