//! Push-T, Rust-native and bit-exact against gym-pusht 0.1.8.
//!
//! gym-pusht runs on pymunk 6.11, which bundles Chipmunk2D 7.0.3. This crate
//! drives the same engine (Debian's `libchipmunk-dev` 7.0.3) through a small FFI
//! module, rebuilds the scene with the same calls in the same order, applies
//! the same PD control in the same floating-point order, and so reproduces
//! gym-pusht's states bit for bit (`tests/conformance.rs` replays seeded action
//! sequences through both). Coverage is computed exactly by convex clipping,
//! seeded resets reproduce numpy's PCG64 draws, and [`render`] draws the
//! 96 x 96 observation image.
//!
//! The one module with `unsafe` is [`chipmunk`]; everything else is safe Rust.

pub mod chipmunk;
pub mod coverage;
pub mod expert;
pub mod pusht;
pub mod render;
pub mod rng;

pub use pusht::{PushT, PushTError, StepResult};
