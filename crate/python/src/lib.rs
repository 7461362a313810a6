//! `import egopm`: the crate's pipeline from Python (PyO3).
//!
//! One [`Model`] holds Stage I, the tokenizer and (optionally) Stage II, as
//! the CLI and the browser's worker do; `Model.predict` runs the same
//! `egopm::pipeline::Pipeline` on numpy frames with the GIL released and
//! returns numpy arrays. Errors are the library's messages: bad input raises
//! `ValueError`, a missing or unreadable file `OSError`.

use egopm::model::stage1::{Sampling, StatePrediction};
use egopm::pipeline::{Pipeline, Request};
use egopm::Error;
use numpy::ndarray::{Array2, Array3, Array4};
use numpy::{IntoPyArray, PyReadonlyArray3, PyReadonlyArray4, PyUntypedArrayMethods};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::path::PathBuf;

fn py_err(e: Error) -> PyErr {
    match e {
        Error::Io { .. } | Error::Missing { .. } => PyOSError::new_err(e.to_string()),
        Error::Invalid(_) | Error::Format { .. } | Error::Version { .. } | Error::Image(_) => PyValueError::new_err(e.to_string()),
        e => PyRuntimeError::new_err(e.to_string()),
    }
}

fn read(path: &PathBuf, what: &str) -> PyResult<Vec<u8>> {
    egopm::io::read_capped(path, egopm::io::MAX_WEIGHT_BYTES, what).map_err(py_err)
}

/// An Ego-PM model: Stage I (hand boxes, robot state, narration), its
/// tokenizer and, when the model has one, Stage II (the next frames).
///
/// `Model(manifest)` reads a model manifest such as the shipped
/// `assets/model.json` (every file checked against its size and SHA-256);
/// `Model.from_files` and `Model.from_bytes` take the files themselves.
#[pyclass(module = "egopm", frozen)]
struct Model {
    pipeline: Pipeline,
}

/// One frame (H x W x C pixels) as RGB bytes at the model's resolution
/// (resized as the CLI resizes an image file, with the same checks).
fn frame_bytes(view: numpy::ndarray::ArrayView3<'_, u8>, name: &str, size: u32) -> PyResult<Vec<u8>> {
    let (h, w, c) = view.dim();
    if !(c == 3 || c == 4) {
        return Err(PyValueError::new_err(format!("{name}: shape ({h}, {w}, {c}); give an H x W x 3 (RGB) or H x W x 4 (RGBA) uint8 array")));
    }
    let data: Vec<u8> = view.iter().copied().collect();
    if (h, w, c) == (size as usize, size as usize, 3) {
        return Ok(data);
    }
    let f = egopm::io::frames::from_pixels(data, w as u32, h as u32, c as u32, name, size).map_err(py_err)?;
    Ok(f.rgb)
}

fn frames_arg(frames: &Bound<'_, PyAny>, size: u32) -> PyResult<[Vec<u8>; 2]> {
    let names = ["frames[0]", "frames[1]"];
    if let Ok(a) = frames.extract::<PyReadonlyArray4<u8>>() {
        if a.shape()[0] != 2 {
            return Err(PyValueError::new_err(format!("frames: shape {:?}; give the two past frames, oldest first (2 x H x W x 3)", a.shape())));
        }
        let v = a.as_array();
        let one = |k: usize| frame_bytes(v.index_axis(numpy::ndarray::Axis(0), k), names[k], size);
        return Ok([one(0)?, one(1)?]);
    }
    let list: Vec<Bound<'_, PyAny>> = frames
        .extract()
        .map_err(|_| PyValueError::new_err("frames: give the two past frames, oldest first, as H x W x 3 uint8 numpy arrays"))?;
    if list.len() != 2 {
        return Err(PyValueError::new_err(format!("frames: {} given; give exactly two (the past frames, oldest first)", list.len())));
    }
    let one = |k: usize| -> PyResult<Vec<u8>> {
        let a: PyReadonlyArray3<u8> = list[k].extract().map_err(|_| {
            PyValueError::new_err(format!("{}: not an H x W x 3 uint8 numpy array (convert with np.asarray(x, dtype=np.uint8))", names[k]))
        })?;
        frame_bytes(a.as_array(), names[k], size)
    };
    Ok([one(0)?, one(1)?])
}

/// `boxes`: per frame a list of up to two boxes (normalized x0, y0, x1, y1),
/// or one box per frame.
fn boxes_arg(boxes: &Bound<'_, PyAny>) -> PyResult<[Vec<[f32; 4]>; 2]> {
    let v: Vec<Vec<[f32; 4]>> = match boxes.extract::<Vec<Vec<[f32; 4]>>>() {
        Ok(v) => v,
        Err(_) => boxes
            .extract::<Vec<[f32; 4]>>()
            .map(|v| v.into_iter().map(|b| vec![b]).collect())
            .map_err(|_| PyValueError::new_err("boxes: give the two frames' hand boxes, [[x0, y0, x1, y1], ...] per frame (normalized to [0, 1])"))?,
    };
    let [a, b]: [Vec<[f32; 4]>; 2] =
        v.try_into().map_err(|v: Vec<_>| PyValueError::new_err(format!("boxes: {} frames' boxes given; give two (one list per past frame)", v.len())))?;
    Ok([a, b])
}

fn state_dict<'py>(py: Python<'py>, s: &StatePrediction) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let hands = Array2::from_shape_vec((s.boxes.len(), 4), s.boxes.iter().flatten().copied().collect())
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    d.set_item("box", s.boxes[0].to_vec().into_pyarray(py))?;
    d.set_item("hands", hands.into_pyarray(py))?;
    d.set_item("presence", s.box_presence.clone().into_pyarray(py))?;
    d.set_item("robot_state", s.robot_state.to_vec().into_pyarray(py))?;
    d.set_item("narration", &s.narration)?;
    Ok(d)
}

#[pymethods]
impl Model {
    /// Reads a model manifest (`assets/model.json`) and the files it names.
    #[new]
    fn new(py: Python<'_>, manifest: PathBuf) -> PyResult<Self> {
        let pipeline = py.allow_threads(|| Pipeline::from_manifest(&manifest)).map_err(py_err)?;
        Ok(Model { pipeline })
    }

    /// From file paths: Stage I's weights, the tokenizer, optionally Stage II's.
    #[staticmethod]
    #[pyo3(signature = (stage1, tokenizer, stage2=None))]
    fn from_files(py: Python<'_>, stage1: PathBuf, tokenizer: PathBuf, stage2: Option<PathBuf>) -> PyResult<Self> {
        let (s1, tok) = (read(&stage1, "stage1")?, read(&tokenizer, "tokenizer")?);
        let s2 = stage2.as_ref().map(|p| read(p, "stage2")).transpose()?;
        let pipeline = py.allow_threads(|| Pipeline::from_bytes(&s1, &tok, s2.as_deref())).map_err(py_err)?;
        Ok(Model { pipeline })
    }

    /// From the files' bytes.
    #[staticmethod]
    #[pyo3(signature = (stage1, tokenizer, stage2=None))]
    fn from_bytes(py: Python<'_>, stage1: &Bound<'_, PyBytes>, tokenizer: &Bound<'_, PyBytes>, stage2: Option<&Bound<'_, PyBytes>>) -> PyResult<Self> {
        let (s1, tok, s2) = (stage1.as_bytes(), tokenizer.as_bytes(), stage2.map(|b| b.as_bytes()));
        let pipeline = py.allow_threads(|| Pipeline::from_bytes(s1, tok, s2)).map_err(py_err)?;
        Ok(Model { pipeline })
    }

    /// The edge of the square frames the model reads and draws.
    #[getter]
    fn resolution(&self) -> u32 {
        self.pipeline.resolution()
    }

    /// Whether the model has Stage II (draws the next frames).
    #[getter]
    fn has_stage2(&self) -> bool {
        self.pipeline.stage2.is_some()
    }

    /// Predicts the next two states (t = 2 and t = 3) from two past frames.
    ///
    /// frames: the two past frames, oldest first: two H x W x 3 uint8 arrays
    ///   (or one 2 x H x W x 3 array), resized to `resolution` when needed.
    /// prompt: the instruction. boxes: the past frames' hand boxes (per
    ///   frame a list of up to two [x0, y0, x1, y1], normalized), or None.
    /// robot_state: the past frames' end-effector x, y, z and gripper
    ///   opening (2 x 4), or None. seed: the noise's (and sampling's) seed.
    /// first_masked: frames[0] is the [MASK] state (an episode's first frame
    ///   has no history). draw: run Stage II (False: Stage I alone).
    /// steps, guidance (action, text): Stage II's settings (default: the
    ///   file's). temperature: 0 greedy narration, else sampled.
    /// states: how many states to predict, t = 2 … t = states + 1 (2 to 16;
    ///   past t = 3 a rollout, each from the two before it).
    /// action_boxes: per predicted state, boxes to act with in place of
    ///   Stage I's (a list of [x0, y0, x1, y1]) or None to keep its own.
    ///
    /// Returns a dict: `states` (a dict per predicted state: `box` (4,),
    /// `hands` (n, 4), `presence` (2,), `robot_state` (4,), `narration`),
    /// `boxes` (K, 4), `robot_state` (K, 4), `narration` (K strings),
    /// `frames` (K x S x S x 3 uint8, or None), `prompt_truncated`,
    /// `timings_ms`; K = `states`.
    #[pyo3(signature = (frames, prompt, boxes=None, robot_state=None, seed=0, *, first_masked=false, draw=true, steps=None, guidance=None, temperature=0.0, states=2, action_boxes=None))]
    #[allow(clippy::too_many_arguments)]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        frames: &Bound<'py, PyAny>,
        prompt: &str,
        boxes: Option<&Bound<'py, PyAny>>,
        robot_state: Option<[[f32; 4]; 2]>,
        seed: u64,
        first_masked: bool,
        draw: bool,
        steps: Option<usize>,
        guidance: Option<[f64; 2]>,
        temperature: f32,
        states: usize,
        action_boxes: Option<Vec<Option<Vec<[f32; 4]>>>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let size = self.pipeline.resolution();
        let frames = frames_arg(frames, size)?;
        let boxes = boxes.filter(|b| !b.is_none()).map(boxes_arg).transpose()?;
        if !(0.0..=10.0).contains(&temperature) {
            return Err(PyValueError::new_err(format!("temperature must be a number from 0 (greedy) to 10, not {temperature}")));
        }
        let sampling = if temperature > 0.0 { Sampling::Seeded { seed, temperature } } else { Sampling::Greedy };
        let pipeline = &self.pipeline;
        let (fp, times) = py
            .allow_threads(|| -> egopm::Result<_> {
                let mut req = Request::new([&frames[0], &frames[1]], boxes, prompt, seed);
                (req.robot_states, req.first_masked, req.draw) = (robot_state, first_masked, draw);
                (req.steps, req.guidance, req.sampling, req.previews) = (steps, guidance, sampling, false);
                (req.states, req.actions) = (states, action_boxes.unwrap_or_default());
                let t = std::time::Instant::now();
                let mut run = pipeline.start(&req)?;
                run.run_to_end(&pipeline.stage1, pipeline.stage2.as_ref())?;
                let times = run.times();
                let fp = pipeline.finish(run)?;
                Ok((fp, (times, t.elapsed().as_secs_f64() * 1e3)))
            })
            .map_err(py_err)?;
        let out = PyDict::new(py);
        let states: Vec<Bound<'_, PyDict>> = fp.prediction.states.iter().map(|s| state_dict(py, s)).collect::<PyResult<_>>()?;
        let k = fp.prediction.states.len();
        let first: Vec<f32> = fp.prediction.states.iter().flat_map(|s| s.boxes[0]).collect();
        let rs: Vec<f32> = fp.prediction.states.iter().flat_map(|s| s.robot_state).collect();
        let shape_err = |e: numpy::ndarray::ShapeError| PyRuntimeError::new_err(e.to_string());
        out.set_item("boxes", Array2::from_shape_vec((k, 4), first).map_err(shape_err)?.into_pyarray(py))?;
        out.set_item("robot_state", Array2::from_shape_vec((k, 4), rs).map_err(shape_err)?.into_pyarray(py))?;
        out.set_item("narration", fp.prediction.states.iter().map(|s| s.narration.clone()).collect::<Vec<_>>())?;
        out.set_item("states", states)?;
        let frames = match fp.frames {
            Some([a, b]) => {
                let (s, n) = (fp.size, 2 + fp.rollout.len());
                let v: Vec<u8> = a.into_iter().chain(b).chain(fp.rollout.into_iter().flatten()).collect();
                Some(Array4::from_shape_vec((n, s, s, 3), v).map_err(shape_err)?.into_pyarray(py))
            }
            None => None,
        };
        out.set_item("frames", frames)?;
        out.set_item("prompt_truncated", fp.prediction.prompt_truncated)?;
        let (t, total) = times;
        let tm = PyDict::new(py);
        for (k, v) in [("input", t.input), ("stage1", t.stage1), ("denoise", t.denoise), ("decode", t.decode), ("total", total)] {
            tm.set_item(k, v)?;
        }
        out.set_item("timings_ms", tm)?;
        Ok(out)
    }

    fn __repr__(&self) -> String {
        let p = &self.pipeline;
        format!(
            "egopm.Model(resolution={}, stage2={})",
            p.resolution(),
            if p.stage2.is_some() { "yes" } else { "no" }
        )
    }
}

/// Reads an image file (PNG or JPEG) as the CLI does, at `size` x `size`:
/// an H x W x 3 uint8 array.
#[pyfunction]
fn read_frame(py: Python<'_>, path: PathBuf, size: u32) -> PyResult<Bound<'_, numpy::PyArray3<u8>>> {
    let bytes = egopm::io::read_capped(&path, egopm::io::MAX_FRAME_BYTES, "image").map_err(py_err)?;
    let f = egopm::io::frames::decode_frame(&bytes, &path.display().to_string(), size).map_err(py_err)?;
    let s = f.size as usize;
    Ok(Array3::from_shape_vec((s, s, 3), f.rgb).map_err(|e| PyRuntimeError::new_err(e.to_string()))?.into_pyarray(py))
}

#[pymodule]
#[pyo3(name = "egopm")]
fn egopm_python(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Model>()?;
    m.add_function(wrap_pyfunction!(read_frame, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
