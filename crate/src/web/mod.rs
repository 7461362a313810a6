//! The browser boundary. [`protocol`] is the one typed message protocol
//! between the page and the model's Web Worker (mirrored by the JSDoc
//! typedefs in `web/protocol.js`); [`session`] is what the worker runs,
//! plain Rust so native tests drive it exactly as the worker does; the
//! wasm-bindgen glue (`bindings` for the worker, `viewer` for the page's
//! viewer; wasm32 only) only converts JS values to and from these types.

#[cfg(feature = "model")]
pub mod protocol;
#[cfg(feature = "model")]
pub mod session;

#[cfg(all(target_arch = "wasm32", feature = "model"))]
mod bindings;
#[cfg(all(target_arch = "wasm32", feature = "viewer"))]
mod viewer;
