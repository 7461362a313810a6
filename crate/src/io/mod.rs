//! Reading what a user hands over: weight files ([`weights`], with their
//! quantized tensors), the safetensors container ([`safetensors`]) and
//! frames in image formats ([`frames`]).

pub mod frames;
pub mod safetensors;
pub mod weights;
