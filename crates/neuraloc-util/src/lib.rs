//! Helpers that more than one neuraloc crate needs and that belong to none of their concepts:
//! writing a file so that a crash never leaves a partial one ([`fs`]), the CPU-time clocks
//! that benchmarks and stage timings read ([`clock`]), and what a process or a child used:
//! wall and CPU time, peak memory ([`process`]); the instruction-set cap of the hand-written
//! kernels ([`simd`]). Each is written once, here; the crates wrap
//! the `std::io::Error` in their own error types, which name the file.

pub mod clock;
pub mod fs;
pub mod process;
pub mod simd;
