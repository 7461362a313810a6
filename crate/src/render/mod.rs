//! Drawing predictions: the viewer's scene ([`scene`]: panels, boxes and
//! tracks as coloured quads), its WebGPU/WebGL renderer ([`gpu`]) and the
//! CPU drawing of frames, boxes and text into images ([`draw`]).

#[cfg(feature = "model")]
pub mod draw;
#[cfg(feature = "viewer")]
pub mod gpu;
pub mod scene;
