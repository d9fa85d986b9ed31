//! The end-to-end tests, one binary: each module used to be its own test
//! target, and one binary links once instead of six times (CI's build is
//! CPU-bound). The process tests take `serial()` so that lease timeouts
//! mean what they say; the quick preset's test does not, and trains
//! beside them at nice 19 while they mostly wait. libtest starts tests in
//! name order on as many threads as cores, and a test waiting for
//! `serial()` holds its thread: hence `background_` sorts first.

mod background_quick_policy;
mod decoupled;
mod distributed;
mod failures;
mod s3;
mod uncoordinated;
