//! The `egopm` command-line tool. Native only: in a wasm32 build (the
//! browser package's tests compile the crate's binaries too) it is empty.

#[cfg(not(target_arch = "wasm32"))]
mod cli;

#[cfg(not(target_arch = "wasm32"))]
fn main() -> std::process::ExitCode {
    cli::main()
}

#[cfg(target_arch = "wasm32")]
fn main() {}
