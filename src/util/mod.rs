//! Small shared helpers: content hashes, atomic writes, natural ordering of file names, UTC
//! dates, the allocator's thresholds.

pub mod alloc;
pub mod fsio;
pub mod hash;
pub mod natural;
pub mod npy;
pub mod opencv;
pub mod progress;
pub mod simd;
pub mod time;

pub use fsio::{write_atomic, FsError};
pub use hash::{hash_bytes, hash_file};
pub use natural::natural_cmp;
