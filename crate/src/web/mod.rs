//! The browser boundary. [`protocol`] is the one typed message protocol
//! between the page and the model's Web Worker (mirrored by the JSDoc
//! typedefs in `web/protocol.js`); [`session`] is what the worker runs,
//! plain Rust so native tests drive it exactly as the worker does; the
//! wasm-bindgen glue (`bindings`, wasm32 only) only converts JS values to
//! and from the protocol's types.

pub mod protocol;
pub mod session;

#[cfg(target_arch = "wasm32")]
mod bindings;
