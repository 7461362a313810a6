//! The `egopm` command-line tool (native builds).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use egopm::data::{self, sheet, stats, window, Dataset, MaskPolicy, WindowSpec};
use egopm::{Error, Result};

#[derive(Parser)]
#[command(name = "egopm", version, about = "Ego-centric Predictive Model (Ego-PM): data, prediction and evaluation")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Inspect the episode dataset.
    #[command(subcommand)]
    Data(DataCommand),
    /// Evaluate models on a split of the dataset.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Predict the next two states (t=2, t=3) from two frames, a prompt and
    /// the frames' hand boxes: boxes and narrations to DIR/prediction.json,
    /// an overlay to DIR/overlay.png.
    ///
    /// Frames (PNG or JPEG, at most 20 megapixels) of any size are converted
    /// to RGB (grayscale expanded, alpha composited on black) and resized to
    /// the model's square resolution (64x64) with a bilinear filter, ignoring
    /// the aspect ratio.
    Predict(PredictArgs),
    /// Write the model manifest the browser loads (each file's path relative
    /// to the manifest, size and SHA-256): `egopm manifest` rewrites
    /// assets/model.json from the shipped files.
    Manifest(ManifestArgs),
    /// Time a model per stage on an example window (assets/examples): load,
    /// warm-up runs, then the median of each stage over --runs predictions.
    /// The wasm counterpart runs in headless Chromium: scripts/bench.sh.
    Bench(BenchArgs),
    /// Store a weight file's tensors quantized (format 2): every tensor of
    /// at least 1,024 weights as Q8_0, Q4_0 or F16 blocks, dequantized to f32
    /// when loaded.
    Quantize(QuantizeArgs),
    /// The out-of-domain check: fit each domain's Φ_V statistics on its
    /// train split and the threshold on val (`fit`), or measure how often it
    /// flags a split and a folder of photographs (`check`).
    #[command(subcommand)]
    Ood(OodCommand),
}

#[derive(Subcommand)]
enum OodCommand {
    /// Per-domain statistics of Stage I's Φ_V descriptions over every
    /// --every-th train frame (up to --max-frames a domain), the threshold at
    /// the --quantile of the val frames' scores: writes the statistics file
    /// (the manifest's `ood`; run `egopm manifest` after).
    Fit(OodFitArgs),
    /// The share of a split's frames (and of --photos' images) the check flags.
    Check(OodCheckArgs),
}

#[derive(Args)]
struct OodFitArgs {
    /// A domain's dataset directory (once per domain).
    #[arg(long = "data", required = true)]
    data: Vec<PathBuf>,
    #[arg(long, default_value = "assets/student/stage1.safetensors")]
    stage1: PathBuf,
    #[arg(long, default_value = "train")]
    train_split: String,
    #[arg(long, default_value = "val")]
    val_split: String,
    /// Every how many frames of a shard to read.
    #[arg(long, default_value_t = 4)]
    every: usize,
    /// At most this many train (and val) frames a domain.
    #[arg(long, default_value_t = 6000)]
    max_frames: usize,
    /// The threshold: this quantile of the val frames' scores (all domains together).
    #[arg(long, default_value_t = 0.99)]
    quantile: f64,
    /// Principal directions a domain's statistics keep: the fewest that explain this fraction of its train frames' variance.
    #[arg(long, default_value_t = 0.9995, conflicts_with = "components")]
    variance: f64,
    /// Principal directions a domain's statistics keep, by number (in place of --variance).
    #[arg(long)]
    components: Option<usize>,
    #[arg(long, default_value = "assets/ood.json")]
    out: PathBuf,
}

#[derive(Args)]
struct OodCheckArgs {
    #[arg(long, default_value = "assets/ood.json")]
    stats: PathBuf,
    #[arg(long, default_value = "assets/student/stage1.safetensors")]
    stage1: PathBuf,
    /// Datasets whose --split frames to check (once per domain).
    #[arg(long = "data")]
    data: Vec<PathBuf>,
    #[arg(long, default_value = "test")]
    split: String,
    #[arg(long, default_value_t = 4)]
    every: usize,
    #[arg(long, default_value_t = 6000)]
    max_frames: usize,
    /// A folder of images (PNG or JPEG) to check, each decoded as an upload is, at this model resolution.
    #[arg(long)]
    photos: Option<PathBuf>,
    #[arg(long, default_value_t = 64)]
    resolution: u32,
    /// Also write every description checked, as JSON ({"what": [[…], …]}), for analysis.
    #[arg(long)]
    dump: Option<PathBuf>,
}

/// The shipped (student) Stage II, which `predict` and `manifest` default to.
const SHIPPED_STAGE2: &str = "assets/student/stage2.safetensors";
/// The shipped out-of-domain statistics (of the student's Stage I).
const DEFAULT_OOD: &str = "assets/ood.json";

#[derive(Args)]
struct BenchArgs {
    #[arg(long, default_value = "assets/student/stage1.safetensors")]
    stage1: PathBuf,
    #[arg(long, default_value = "assets/student/stage2.safetensors")]
    stage2: PathBuf,
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
    /// The example window to predict (an `id` of EXAMPLES/examples.json).
    #[arg(long, default_value = "push")]
    example: String,
    #[arg(long, default_value = "assets/examples")]
    examples: PathBuf,
    /// Denoising steps a frame (default: the model's own).
    #[arg(long)]
    steps: Option<usize>,
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    #[arg(long, default_value_t = 7)]
    runs: usize,
    /// CPU threads for candle (sets RAYON_NUM_THREADS; 0: every core).
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Print the report as one JSON line.
    #[arg(long)]
    json: bool,
    /// Time Stage II's UNet and decoder and Stage I's narration step alone
    /// on the inputs in this file (`python -m tools.peers.export`, the peer
    /// benchmark's) instead of whole predictions; reports the largest
    /// difference from PyTorch's outputs.
    #[arg(long)]
    modules: Option<PathBuf>,
}

#[derive(Args)]
struct QuantizeArgs {
    /// An f32 weight file (stage1, stage2, vae, ...).
    #[arg(long)]
    weights: PathBuf,
    /// q8_0, q4_0 or f16; or f32 to turn a quantized file back into f32
    /// (format 1, what the PyTorch side reads).
    #[arg(long, default_value = "q8_0")]
    dtype: String,
    /// The tokenizer the weights go with: its SHA-256 goes into the header
    /// and loading them with another tokenizer is refused.
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
}

fn bench(a: BenchArgs) -> Result<()> {
    if a.threads > 0 {
        // before candle's first use: its CPU kernels read this once
        std::env::set_var("RAYON_NUM_THREADS", a.threads.to_string());
    }
    let start = std::time::Instant::now();
    let clock = move || start.elapsed().as_secs_f64() * 1e3;
    if let Some(inputs) = &a.modules {
        let s1 = read(&a.stage1)?;
        let r = egopm::bench::modules(clock, &read(&a.stage2)?, Some(&s1), &read(inputs)?, a.warmup, a.runs)?;
        if a.json {
            let mut v = serde_json::to_value(&r).map_err(|e| Error::Invalid(e.to_string()))?;
            v["threads"] = candle_core::utils::get_num_threads().into();
            v["stage1_file"] = a.stage1.display().to_string().into();
            v["stage2_file"] = a.stage2.display().to_string().into();
            println!("{v}");
        } else {
            println!("medians of {} runs after {} warm-up(s), ms: UNet {:.3}, decoder {:.3}, narration step {:.3} (largest \
                      difference from the reference outputs: {:.2e}, {:.2e}, {:.2e})", r.runs, r.warmup, r.unet, r.decoder,
                     r.narration.unwrap_or(f64::NAN), r.unet_max_diff, r.decoder_max_diff,
                     r.narration_max_diff.unwrap_or(f32::NAN));
        }
        return Ok(());
    }
    let dir = a.examples.as_path();
    let file = dir.join("examples.json");
    let name = file.display().to_string();
    let list: serde_json::Value = serde_json::from_slice(&read(&file)?).map_err(|e| Error::Format { file: name.clone(), msg: e.to_string() })?;
    let e = list["examples"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|e| e["id"] == a.example.as_str())
        .ok_or_else(|| Error::Invalid(format!("no example `{}` in {name}", a.example)))?;
    let bad = || Error::Format { file: name.clone(), msg: format!("example `{}` lacks frames, prompt or boxes", a.example) };
    let frame = |k: usize| e["frames"][k].as_str().ok_or_else(bad).and_then(|f| read(&dir.join(f)));
    let boxes: [[f32; 4]; 2] = serde_json::from_value(e["boxes"].clone()).map_err(|_| bad())?;
    let (prev, last) = (frame(0)?, frame(1)?);
    let ex = egopm::bench::Example {
        prev: &prev,
        last: &last,
        prompt: e["prompt"].as_str().ok_or_else(bad)?,
        boxes: [vec![boxes[0]], vec![boxes[1]]],
    };
    let r = egopm::bench::run(clock, &read(&a.stage1)?, &read(&a.tokenizer)?, &read(&a.stage2)?, &ex, a.steps, a.warmup, a.runs)?;
    let threads = candle_core::utils::get_num_threads();
    if a.json {
        let mut v = serde_json::to_value(&r).map_err(|e| Error::Invalid(e.to_string()))?;
        v["threads"] = threads.into();
        v["stage1_file"] = a.stage1.display().to_string().into();
        v["stage2_file"] = a.stage2.display().to_string().into();
        println!("{v}");
    } else {
        println!("{} + {}, native, {threads} thread(s)", a.stage1.display(), a.stage2.display());
        println!("{r}");
    }
    Ok(())
}

fn quantize(a: QuantizeArgs) -> Result<()> {
    let bytes = read(&a.weights)?;
    if a.dtype == "f32" {
        if a.tokenizer.is_some() {
            return Err(Error::Invalid("--dtype f32 keeps the file's tokenizer reference; drop --tokenizer".into()));
        }
        let (out, n) = egopm::io::weights::dequantize_file(&bytes, &a.weights.display().to_string())?;
        std::fs::write(&a.out, &out).map_err(|e| Error::Io { path: a.out.clone(), source: e })?;
        println!("{}: {n} tensors dequantized to f32, {} -> {} bytes", a.out.display(), bytes.len(), out.len());
        return Ok(());
    }
    let q = egopm::io::weights::Quant::parse(&a.dtype)?;
    let tok = a.tokenizer.as_deref().map(read).transpose()?;
    let (out, n) = egopm::io::weights::quantize(&bytes, &a.weights.display().to_string(), q, tok.as_deref())?;
    std::fs::write(&a.out, &out).map_err(|e| Error::Io { path: a.out.clone(), source: e })?;
    println!("{}: {n} tensors as {}, {} -> {} bytes", a.out.display(), q.name(), bytes.len(), out.len());
    Ok(())
}

#[derive(Args)]
struct ManifestArgs {
    /// Stage I's weights (default: the shipped student).
    #[arg(long, default_value = "assets/student/stage1.safetensors")]
    stage1: PathBuf,
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
    /// Stage II's weights; by default assets/student/stage2.safetensors when it exists.
    #[arg(long)]
    stage2: Option<PathBuf>,
    /// The out-of-domain statistics; by default assets/ood.json when it exists.
    #[arg(long)]
    ood: Option<PathBuf>,
    #[arg(long, default_value = "assets/model.json")]
    out: PathBuf,
}

fn write_manifest(a: ManifestArgs) -> Result<()> {
    let stage2 = a.stage2.or_else(|| Some(PathBuf::from(SHIPPED_STAGE2)).filter(|p| p.exists()));
    let dir = a.out.parent().map(|p| p.to_path_buf()).unwrap_or_default();
    let mut named = vec![("stage1", a.stage1), ("tokenizer", a.tokenizer)];
    if let Some(p) = stage2 {
        named.push(("stage2", p));
    }
    if let Some(p) = a.ood.or_else(|| Some(PathBuf::from(DEFAULT_OOD)).filter(|p| p.exists())) {
        named.push(("ood", p));
    }
    let mut files = Vec::new();
    for (name, p) in &named {
        let rel = pathdiff(p, &dir);
        files.push((*name, rel, read(p)?));
    }
    let refs: Vec<(&str, &str, &[u8])> = files.iter().map(|(n, r, b)| (*n, r.as_str(), b.as_slice())).collect();
    let json = egopm::io::manifest::manifest(&refs);
    let text = serde_json::to_string_pretty(&json).map_err(|e| Error::Invalid(e.to_string()))? + "\n";
    std::fs::write(&a.out, text).map_err(|e| Error::Io { path: a.out.clone(), source: e })?;
    println!("wrote {} ({} files)", a.out.display(), files.len());
    Ok(())
}

/// `p` relative to `dir` when it lies under it, else as given.
fn pathdiff(p: &std::path::Path, dir: &std::path::Path) -> String {
    p.strip_prefix(dir).unwrap_or(p).to_string_lossy().replace('\\', "/")
}

#[derive(Args)]
struct PredictArgs {
    /// Out-of-domain statistics (`egopm ood fit`): a warning when the frames
    /// look unlike every training domain, and "ood" in prediction.json. The
    /// default is used where it is the Stage I's; `none`: no check.
    #[arg(long, default_value = DEFAULT_OOD)]
    ood: String,
    /// The two past frames, oldest first (t=0, t=1).
    #[arg(long, num_args = 2, value_names = ["PREV", "LAST"], required = true)]
    frames: Vec<PathBuf>,
    /// What the hand is doing, e.g. "push the puck to the goal". Longer than
    /// the model reads (16 tokens) is cut with a warning.
    #[arg(long)]
    prompt: String,
    /// The two frames' hand boxes, normalized xyxy in [0,1]:
    /// "x0,y0,x1,y1;x0,y0,x1,y1" (a frame with two hands: 8 numbers). Omitted:
    /// no action history.
    #[arg(long)]
    boxes: Option<String>,
    /// The two frames' robot states, end-effector x,y,z and gripper opening:
    /// "x,y,z,g;x,y,z,g" (robot data). Omitted: none.
    #[arg(long)]
    robot_state: Option<String>,
    /// Seed for sampling (and, with Stage II, the noise).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Sampling temperature for the narration; 0 is greedy.
    #[arg(long, default_value_t = 0.0)]
    temperature: f32,
    /// Stage I weights (default: the shipped student; the teacher is
    /// assets/stage1.safetensors).
    #[arg(long, default_value = "assets/student/stage1.safetensors")]
    weights: PathBuf,
    /// Stage II weights: also draw the frames t=2 and t=3 (DIR/t2.png,
    /// DIR/t3.png, every step's preview in DIR/steps/). Default:
    /// assets/student/stage2.safetensors when it exists (the teacher:
    /// assets/stage2.safetensors); "none": Stage I only.
    #[arg(long)]
    stage2: Option<String>,
    /// Denoising steps (default: the Stage II model's own).
    #[arg(long)]
    steps: Option<usize>,
    /// Classifier-free guidance scales "ACTION,TEXT" (default: the Stage II
    /// model's own; 1 leaves that condition unguided, more follows it harder).
    #[arg(long)]
    guidance: Option<String>,
    /// Predict K states, t=2 … t=K+1 (2 to 16): past t=3 each from the two
    /// before it ("dream on"). With K > 2 also writes DIR/rollout.gif (every
    /// drawn state, animated), DIR/rollout-strip.png and every state in
    /// prediction.json.
    #[arg(long, default_value_t = 2, value_name = "K")]
    rollout: usize,
    /// Act with these boxes in place of Stage I's, one group per predicted
    /// state from t=2: "x0,y0,x1,y1;x0,y0,x1,y1" (8 numbers for two hands; an
    /// empty group or "-" keeps Stage I's; write `--action-boxes=-;…` when
    /// it starts with "-"). Stage II draws the given action
    /// and the next state reads it (a counterfactual).
    #[arg(long)]
    action_boxes: Option<String>,
    /// Tokenizer.
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
    /// How overlay.png is drawn: "cpu", or "gpu" (wgpu offscreen: Vulkan or
    /// GL; the same scene and the same pixels as the browser's viewer).
    #[arg(long, default_value = "cpu", value_parser = ["cpu", "gpu"])]
    render: String,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Stage I on the windows of a split: Hand IoU and GIoU at t=2 and t=3,
    /// narration exact match and token accuracy, against copy-last-box,
    /// constant-velocity extrapolation and the blind box-only model.
    Stage1(EvalStage1Args),
    /// Stage II on the windows of a split: PSNR and SSIM of t=2 and t=3
    /// (whole frame and moving region), sharpness ratio, CLIP score, Fréchet
    /// distance on Φ_V embeddings and Hand IoU, against copy-last-frame.
    Stage2(EvalStage2Args),
    /// Zero-shot task accuracy of the CLIP (Φ_V, ψ): for each frame, which
    /// task's canonical instruction scores highest.
    Clip(EvalClipArgs),
}

#[derive(Subcommand)]
enum DataCommand {
    /// Per-task statistics: episodes, frames, expert success, box size and motion.
    Stats(DataStatsArgs),
    /// Draw a PNG contact sheet of one episode or of random windows, with
    /// boxes, phase and narration, to check labels by eye.
    Sheet(DataSheetArgs),
}

#[derive(Args)]
struct EvalStage1Args {
    #[command(flatten)]
    data: DataArgs,
    /// Split to evaluate on.
    #[arg(long, default_value = "test")]
    split: String,
    /// Stage I weights (repeatable: one row each; `NAME=FILE` names the row).
    #[arg(long = "weights", default_values = ["assets/stage1.safetensors"])]
    weights: Vec<String>,
    /// The blind baseline's weights (`python -m train.model.stage1.blind`); "none" skips it.
    #[arg(long, default_value = "assets/blind.safetensors")]
    blind: String,
    /// Tokenizer.
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
    /// Evaluate a seeded sample of this many windows (default: all).
    #[arg(long)]
    max_windows: Option<usize>,
    #[command(flatten)]
    window: WindowArgs,
}

#[derive(Args)]
struct EvalStage2Args {
    #[command(flatten)]
    data: DataArgs,
    #[arg(long, default_value = "test")]
    split: String,
    /// Stage I weights (predicts the actions Stage II draws).
    #[arg(long, default_value = "assets/stage1.safetensors")]
    stage1: PathBuf,
    /// Stage II weights (repeatable: one row each; `NAME=FILE[@STEPS]`).
    #[arg(long = "weights", default_values = ["assets/stage2.safetensors"])]
    weights: Vec<String>,
    /// The CLIP scoring the frames (CLIP score, Fréchet embeddings).
    #[arg(long, default_value = "assets/clip.safetensors")]
    clip: PathBuf,
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
    /// Evaluate a seeded sample of this many windows (default: all).
    #[arg(long)]
    max_windows: Option<usize>,
    /// Also write a contact sheet of this many windows (first model).
    #[arg(long)]
    sheet: Option<PathBuf>,
    #[arg(long, default_value_t = 10)]
    sheet_windows: usize,
    /// Also run the steering test on this many windows (first model):
    /// t = 2's predicted box moved by ±0.1 in x and y.
    #[arg(long)]
    steer_windows: Option<usize>,
    /// The steering test's contact sheet.
    #[arg(long)]
    steer_sheet: Option<PathBuf>,
    /// Image-to-image strength (default: the model's): the fraction of the
    /// schedule run, starting from the last frame's latent noised to it.
    #[arg(long)]
    strength: Option<f64>,
    /// Skip the metrics (sheets and steering only).
    #[arg(long)]
    no_metrics: bool,
    /// Seeds each model draws every window with: 2 or more add the seed
    /// spread and best-of/mean-of over the changed region.
    #[arg(long, default_value_t = 4)]
    seeds: usize,
    /// Classifier-free guidance scales "ACTION,TEXT" (default: each file's).
    #[arg(long)]
    guidance: Option<String>,
    #[command(flatten)]
    window: WindowArgs,
}

#[derive(Args)]
struct EvalClipArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Split to evaluate on.
    #[arg(long, default_value = "test")]
    split: String,
    /// CLIP weights (safetensors from `python -m train.model.clip_train`).
    #[arg(long, default_value = "assets/clip.safetensors")]
    weights: PathBuf,
    /// Tokenizer.
    #[arg(long, default_value = "assets/tokenizer.json")]
    tokenizer: PathBuf,
}

#[derive(Args)]
struct DataStatsArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Only these splits (repeatable; default: all).
    #[arg(long = "split")]
    splits: Vec<String>,
    #[command(flatten)]
    window: WindowArgs,
}

#[derive(Args)]
struct DataSheetArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Episode id `split/task/seed` (e.g. test/pick-place/200000).
    #[arg(long, conflicts_with = "windows")]
    episode: Option<String>,
    /// Draw this many random windows instead of an episode.
    #[arg(long)]
    windows: Option<usize>,
    /// Windows from these splits only (repeatable; default: all).
    #[arg(long = "split")]
    splits: Vec<String>,
    /// Windows from this task only.
    #[arg(long)]
    task: Option<String>,
    /// Seed for picking windows.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Frames per row for an episode sheet.
    #[arg(long, default_value_t = 6)]
    cols: u32,
    #[command(flatten)]
    window: WindowArgs,
    /// Output PNG.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Args)]
struct DataArgs {
    /// Dataset directory (holding manifest.json).
    #[arg(long, env = "EGOPM_DATA", default_value_os_t = data::default_data_dir())]
    data: PathBuf,
}

#[derive(Args)]
struct WindowArgs {
    /// Environment steps between the states of a window.
    #[arg(long, default_value_t = 8)]
    stride: u32,
    /// Mask t=0 in every window (Algorithm 1), not only where it precedes the episode.
    #[arg(long)]
    mask_always: bool,
}

impl WindowArgs {
    fn spec(&self) -> WindowSpec {
        WindowSpec {
            stride_steps: self.stride,
            mask: if self.mask_always { MaskPolicy::Always } else { MaskPolicy::WhenMissing },
        }
    }
}

/// Rows a window sheet may have (each is about 1 MB of image).
const MAX_SHEET_WINDOWS: usize = 64;

fn bar(len: usize, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

fn check_splits(ds: &Dataset, splits: &[String]) -> Result<()> {
    for s in splits {
        if !ds.manifest.splits.contains_key(s) {
            let have: Vec<&String> = ds.manifest.splits.keys().collect();
            return Err(Error::Invalid(format!("no split {s:?} in this dataset (it has {have:?})")));
        }
    }
    Ok(())
}

/// A weight (or other model) file, refused past `egopm::io::MAX_WEIGHT_BYTES`.
fn read(path: &std::path::Path) -> Result<Vec<u8>> {
    read_at_most(path, egopm::io::MAX_WEIGHT_BYTES, "weight")
}

fn read_at_most(path: &std::path::Path, limit: u64, what: &str) -> Result<Vec<u8>> {
    egopm::io::read_capped(path, limit, what).map_err(|e| match e {
        Error::Missing { .. } => Error::Invalid(format!("{}: no such file", path.display())),
        e => e,
    })
}

/// Parses `--boxes`: two groups separated by `;`, each 4 or 8 numbers.
fn parse_boxes(s: &str) -> Result<[Vec<[f32; 4]>; 2]> {
    let groups: Vec<&str> = s.split(';').collect();
    if groups.len() != 2 {
        return Err(Error::Invalid(format!(
            "--boxes needs the two frames' boxes separated by ';' (\"x0,y0,x1,y1;x0,y0,x1,y1\"), got {} group(s)",
            groups.len()
        )));
    }
    let mut out: [Vec<[f32; 4]>; 2] = [Vec::new(), Vec::new()];
    for (k, g) in groups.iter().enumerate() {
        let v: Vec<f32> = g
            .split(',')
            .map(|x| x.trim().parse::<f32>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| Error::Invalid(format!("--boxes: {g:?} is not a list of numbers")))?;
        if v.is_empty() || v.len() % 4 != 0 || v.len() > 8 {
            return Err(Error::Invalid(format!("--boxes: frame {} has {} numbers; give 4 per box (x0,y0,x1,y1), at most 2 boxes", k + 1, v.len())));
        }
        out[k] = v.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
        for b in &out[k] {
            egopm::model::stage1::Action { boxes: vec![*b], robot_state: None }
                .validate()
                .map_err(|e| Error::Invalid(format!("--boxes: frame {}: {e}", k + 1)))?;
        }
    }
    Ok(out)
}

fn predict(a: PredictArgs) -> Result<()> {
    use egopm::model::stage1::{Sampling, StageOne};
    use std::time::Instant;
    let t_all = Instant::now();
    if a.frames.len() != 2 {
        return Err(Error::Invalid(format!("--frames takes exactly two images (PREV LAST), got {}", a.frames.len())));
    }
    let boxes = a.boxes.as_deref().map(parse_boxes).transpose()?;
    let guidance = a.guidance.as_deref().map(parse_guidance).transpose()?;
    let robot_states = a.robot_state.as_deref().map(parse_robot_states).transpose()?;
    let overrides = a.action_boxes.as_deref().map(|s| parse_action_boxes(s, a.rollout)).transpose()?.unwrap_or_default();
    let tok = egopm::model::tokenizer::TextTokenizer::from_file(&a.tokenizer)?;
    let s1_bytes = read(&a.weights)?;
    let model = StageOne::from_bytes(&s1_bytes, &a.weights.display().to_string())?;
    if !(a.temperature >= 0.0 && a.temperature <= 10.0) {
        return Err(Error::Invalid(format!("--temperature must be a number from 0 (greedy) to 10, not {}", a.temperature)));
    }
    let sampling = if a.temperature > 0.0 {
        Sampling::Seeded { seed: a.seed, temperature: a.temperature }
    } else {
        Sampling::Greedy
    };
    let stage2: Option<PathBuf> = match a.stage2.as_deref() {
        Some("none") => None,
        Some(p) => Some(PathBuf::from(p)),
        None => Some(PathBuf::from(SHIPPED_STAGE2)).filter(|p| p.exists()),
    };
    let s2 = stage2.as_ref().map(|p| egopm::model::stage2::StageTwo::from_bytes(&read(p)?, &p.display().to_string())).transpose()?;
    let mut pipeline = egopm::pipeline::Pipeline::new(model, tok, s2)?;
    if let Some(stats) = ood_stats(&a.ood, &s1_bytes)? {
        pipeline.set_ood(stats)?;
    }
    let load_ms = t_all.elapsed().as_secs_f64() * 1e3;
    let size = pipeline.resolution();
    let bytes: Vec<Vec<u8>> = a.frames.iter().map(|p| read_at_most(p, egopm::io::MAX_FRAME_BYTES, "image")).collect::<Result<_>>()?;
    let names: Vec<String> = a.frames.iter().map(|p| p.display().to_string()).collect();
    let frames = egopm::io::frames::decode_pair((&bytes[0], &names[0]), (&bytes[1], &names[1]), size)?;
    for (f, n) in frames.iter().zip(&names) {
        for note in &f.notes {
            eprintln!("note: {n}: {note}");
        }
    }
    let t = Instant::now();
    std::fs::create_dir_all(&a.out).map_err(|e| Error::Io { path: a.out.clone(), source: e })?;
    let dir = a.out.join("steps");
    if pipeline.stage2.is_some() {
        std::fs::create_dir_all(&dir).map_err(|e| Error::Io { path: dir.clone(), source: e })?;
    }
    let mut req = egopm::pipeline::Request::new([&frames[0].rgb, &frames[1].rgb], boxes.clone(), &a.prompt, a.seed);
    (req.steps, req.sampling, req.guidance, req.robot_states) = (a.steps, sampling, guidance, robot_states);
    (req.states, req.actions) = (a.rollout, overrides);
    let mut run = pipeline.start(&req)?;
    let ood = pipeline.check_ood(&run).transpose()?;
    if let Some(o) = ood.as_ref().filter(|o| o.flagged) {
        eprintln!("warning: these frames do not look like the scenes the model was trained on (score {:.1}, at most {:.1} for {}'s val frames): the prediction is likely meaningless",
                  o.score, o.threshold, o.nearest);
    }
    while let Some(ev) = pipeline.next(&mut run)? {
        if let egopm::pipeline::Event::Step { frame, index, preview: Some(p), .. } = ev {
            let rgb = egopm::pipeline::tensor_to_rgb(&p)?;
            let img = image::RgbImage::from_raw(size, size, rgb).ok_or_else(|| Error::Invalid("bad preview size".into()))?;
            img.save(dir.join(format!("t{}_{index:02}.png", frame + 2)))?;
        }
    }
    let (times, steps_run) = (run.times(), pipeline.stage2.as_ref().map(|_| run.steps_per_frame()));
    let fp = pipeline.finish(run)?;
    let drawn_all: Vec<&[u8]> = fp.frames.iter().flatten().chain(&fp.rollout).map(|f| f.as_slice()).collect();
    for (k, f) in drawn_all.iter().enumerate() {
        let img = image::RgbImage::from_raw(size, size, f.to_vec()).ok_or_else(|| Error::Invalid("bad frame size".into()))?;
        img.save(a.out.join(format!("t{}.png", k + 2)))?;
    }
    if a.rollout > 2 {
        write_rollout(&a.out, &frames[1].rgb, &drawn_all, &fp.prediction.states, size)?;
    }
    let drawn = fp.frames;
    let pred = fp.prediction;
    let stage1_ms = t.elapsed().as_secs_f64() * 1e3;
    if pred.prompt_truncated {
        eprintln!("warning: the prompt is longer than the model reads ({} tokens); it was cut", pipeline.stage1.cfg.max_prompt_tokens);
    }
    let first = |s: &egopm::model::stage1::StatePrediction| s.boxes[0];
    let inputs = boxes.clone().unwrap_or_default();
    let predicted: Vec<Vec<[f32; 4]>> = pred.states.iter().map(|s| s.boxes.clone()).collect();
    let narr: Vec<String> = pred.states.iter().map(|s| s.narration.clone()).collect();
    // the overlay shows t=2 and t=3 (a rollout's later states are in its strip and GIF)
    let picture = egopm::render::draw::overlay(
        &frames[1].rgb,
        drawn.as_ref().map(|d| [d[0].as_slice(), d[1].as_slice()]),
        size,
        &inputs,
        &predicted[..2],
        &narr[..2],
    )?
    .scene()?;
    let rgba = match a.render.as_str() {
        "gpu" => {
            runtime_dir();
            egopm::render::gpu::render_offscreen(&picture)?.0
        }
        _ => picture.rasterize(),
    };
    let rgb: Vec<u8> = rgba.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
    let img = image::RgbImage::from_raw(picture.width, picture.height, rgb)
        .ok_or_else(|| Error::Invalid("the overlay has the wrong size".into()))?;
    let overlay = a.out.join("overlay.png");
    img.save(&overlay)?;
    let json = serde_json::json!({
        "boxes": pred.states.iter().map(first).collect::<Vec<_>>(),
        "hands": predicted,
        "narration": narr,
        "seed": a.seed,
        "temperature": a.temperature,
        "prompt": a.prompt,
        "prompt_truncated": pred.prompt_truncated,
        "input_boxes": boxes,
        "input_robot_state": robot_states,
        "robot_state": pred.states.iter().map(|s| s.robot_state).collect::<Vec<_>>(),
        "states": pred.states.len(),
        "action_boxes": a.action_boxes,
        "ood": ood,
        "resolution": size,
        "weights": a.weights.display().to_string(),
        "stage2": stage2.as_ref().map(|p| p.display().to_string()),
        "steps": steps_run,
        "guidance": pipeline.stage2.as_ref().map(|s2| guidance.unwrap_or([s2.cfg.guidance_action, s2.cfg.guidance_text])),
        // the per-stage split of the browser's `prediction` message (decoding = every step's preview and the frames)
        "timings_ms": serde_json::json!({"load": load_ms, "input": times.input, "stage1": times.stage1,
            "denoise": times.denoise, "decode": times.decode, "stages": stage1_ms, "total": t_all.elapsed().as_secs_f64() * 1e3}),
    });
    let path = a.out.join("prediction.json");
    std::fs::write(&path, serde_json::to_string_pretty(&json).unwrap_or_default() + "\n")
        .map_err(|e| Error::Io { path: path.clone(), source: e })?;
    for (k, s) in pred.states.iter().enumerate() {
        let b = first(s);
        println!("t={}: box [{:.3}, {:.3}, {:.3}, {:.3}]  \"{}\"", k + 2, b[0], b[1], b[2], b[3], s.narration);
    }
    println!("wrote {} and {}", path.display(), overlay.display());
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Manifest(a) => write_manifest(a),
        Command::Ood(OodCommand::Fit(a)) => ood_fit(a),
        Command::Ood(OodCommand::Check(a)) => ood_check(a),
        Command::Bench(a) => bench(a),
        Command::Quantize(a) => quantize(a),
        Command::Predict(a) => predict(a),
        Command::Eval(EvalCommand::Stage1(a)) => eval_stage1(a),
        Command::Eval(EvalCommand::Stage2(a)) => eval_stage2(a),
        Command::Eval(EvalCommand::Clip(a)) => eval_clip(a),
        Command::Data(DataCommand::Stats(a)) => data_stats(a),
        Command::Data(DataCommand::Sheet(a)) => data_sheet(a),
    }
}

/// The out-of-domain statistics for `predict`: `--ood FILE`, checked against
/// the Stage I in use; by default assets/ood.json where it is that Stage I's
/// (else none, with a note); `none`: no check.
fn ood_stats(arg: &str, stage1: &[u8]) -> Result<Option<egopm::model::ood::OodStats>> {
    let default = arg == DEFAULT_OOD;
    let path = PathBuf::from(arg);
    if arg == "none" || (default && !path.exists()) {
        return Ok(None);
    }
    let stats = egopm::model::ood::OodStats::from_bytes(&read_at_most(&path, egopm::io::MAX_SMALL_BYTES, "statistics")?, arg)?;
    if stats.stage1_sha256 != egopm::io::sha256_hex(stage1) {
        if default {
            eprintln!("note: {arg} is for another Stage I: no out-of-domain check (give --ood FILE made by `egopm ood fit` for this one)");
            return Ok(None);
        }
        return Err(Error::Invalid(format!("--ood {arg}: made with another Stage I than --weights (run `egopm ood fit --stage1 …`)")));
    }
    Ok(Some(stats))
}

fn ood_fit(a: OodFitArgs) -> Result<()> {
    use egopm::model::ood::{quantile, DomainStats, Keep, OodStats, FORMAT, VERSION};
    let bytes = read(&a.stage1)?;
    let s1 = egopm::model::stage1::StageOne::from_bytes(&bytes, &a.stage1.display().to_string())?;
    let (mut domains, mut vals) = (Vec::new(), Vec::new());
    for dir in &a.data {
        let ds = Dataset::open(dir)?;
        check_splits(&ds, &[a.train_split.clone(), a.val_split.clone()])?;
        let name = ds.manifest.domain.clone();
        let pb = bar(ds.manifest.shards_of(&a.train_split).count(), &format!("{name} {}", a.train_split));
        let train = egopm::eval::ood::describe_split(&s1, &ds, &a.train_split, a.every, a.max_frames, |d, _| pb.set_position(d as u64))?;
        pb.finish_and_clear();
        let keep = a.components.map_or(Keep::Variance(a.variance), Keep::Directions);
        domains.push(DomainStats::fit(&name, &train, keep)?);
        let pb = bar(ds.manifest.shards_of(&a.val_split).count(), &format!("{name} {}", a.val_split));
        vals.push((name, egopm::eval::ood::describe_split(&s1, &ds, &a.val_split, a.every, a.max_frames, |d, _| pb.set_position(d as u64))?));
        pb.finish_and_clear();
    }
    let mut stats = OodStats { format: FORMAT.into(), version: VERSION, stage1_sha256: egopm::io::sha256_hex(&bytes), domains,
                               threshold: 1.0, calibration: serde_json::Value::Null };
    let scores: Vec<(String, f32)> = vals.iter().flat_map(|(n, v)| v.iter().map(move |d| (n.clone(), d))).map(|(n, d)| Ok((n, stats.score(d)?.0))).collect::<Result<_>>()?;
    let all: Vec<f32> = scores.iter().map(|s| s.1).collect();
    stats.threshold = quantile(&all, a.quantile);
    let per: serde_json::Map<String, serde_json::Value> = stats.domains.iter().map(|d| {
        let v: Vec<f32> = scores.iter().filter(|s| s.0 == d.name).map(|s| s.1).collect();
        let flagged = v.iter().filter(|&&x| x > stats.threshold).count();
        (d.name.clone(), serde_json::json!({"train_frames": d.frames, "val_frames": v.len(), "val_flagged": flagged,
                                            "val_median": quantile(&v, 0.5)}))
    }).collect();
    stats.calibration = serde_json::json!({"split": a.val_split, "quantile": a.quantile, "every": a.every, "domains": per});
    std::fs::write(&a.out, serde_json::to_string(&stats).unwrap_or_default() + "\n").map_err(|e| Error::Io { path: a.out.clone(), source: e })?;
    println!("threshold {:.3} (the {} quantile of {} {} frames' scores); {}", stats.threshold, a.quantile, all.len(), a.val_split,
             serde_json::to_string(&stats.calibration["domains"]).unwrap_or_default());
    println!("wrote {} (run `egopm manifest` to list it)", a.out.display());
    Ok(())
}

fn ood_check(a: OodCheckArgs) -> Result<()> {
    let stats = egopm::model::ood::OodStats::from_bytes(&read_at_most(&a.stats, egopm::io::MAX_SMALL_BYTES, "statistics")?, &a.stats.display().to_string())?;
    let bytes = read(&a.stage1)?;
    if egopm::io::sha256_hex(&bytes) != stats.stage1_sha256 {
        return Err(Error::Invalid(format!("{} was made with another Stage I than {}", a.stats.display(), a.stage1.display())));
    }
    let s1 = egopm::model::stage1::StageOne::from_bytes(&bytes, &a.stage1.display().to_string())?;
    let report = |what: &str, scores: &[f32]| {
        let flagged = scores.iter().filter(|&&s| s > stats.threshold).count();
        println!("{what:<28} {:>6} frames  flagged {:>5} ({:>5.1}%)  median score {:>8.2}", scores.len(), flagged,
                 100.0 * flagged as f64 / scores.len().max(1) as f64, egopm::model::ood::quantile(scores, 0.5));
    };
    println!("threshold {:.3}", stats.threshold);
    let mut dumped = serde_json::Map::new();
    for dir in &a.data {
        let ds = Dataset::open(dir)?;
        check_splits(&ds, std::slice::from_ref(&a.split))?;
        let pb = bar(ds.manifest.shards_of(&a.split).count(), &format!("{} {}", ds.manifest.domain, a.split));
        let d = egopm::eval::ood::describe_split(&s1, &ds, &a.split, a.every, a.max_frames, |d, _| pb.set_position(d as u64))?;
        pb.finish_and_clear();
        let scores: Vec<f32> = d.iter().map(|d| stats.score(d).map(|s| s.0)).collect::<Result<_>>()?;
        report(&format!("{} {}", ds.manifest.domain, a.split), &scores);
        dumped.insert(format!("{} {}", ds.manifest.domain, a.split), serde_json::json!(d));
    }
    if let Some(dir) = &a.photos {
        let d = egopm::eval::ood::describe_images(&s1, dir, a.resolution)?;
        let scores: Vec<f32> = d.iter().map(|(_, d)| stats.score(d).map(|s| s.0)).collect::<Result<_>>()?;
        report(&format!("photos ({})", dir.display()), &scores);
        dumped.insert("photos".into(), serde_json::json!(d.iter().map(|x| &x.1).collect::<Vec<_>>()));
    }
    if let Some(p) = &a.dump {
        std::fs::write(p, serde_json::Value::Object(dumped).to_string()).map_err(|e| Error::Io { path: p.clone(), source: e })?;
    }
    Ok(())
}

fn eval_stage1(a: EvalStage1Args) -> Result<()> {
    let EvalStage1Args { data, split, weights, blind, tokenizer, max_windows, window } = a;
    let ds = Dataset::open(&data.data)?;
    check_splits(&ds, std::slice::from_ref(&split))?;
    let tok = egopm::model::tokenizer::TextTokenizer::from_file(&tokenizer)?;
    let mut models = Vec::new();
    for w in &weights {
        let (name, file) = match w.split_once('=') {
            Some((n, f)) => (n.to_string(), PathBuf::from(f)),
            None => {
                let f = PathBuf::from(w);
                let stem = f.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| w.clone());
                (stem, f)
            }
        };
        models.push((name, egopm::model::stage1::StageOne::from_bytes(&read(&file)?, &file.display().to_string())?));
    }
    let blind_model = if blind == "none" {
        None
    } else {
        let p = PathBuf::from(&blind);
        Some(egopm::model::stage1::blind::Blind::from_bytes(&read(&p)?, &blind)?)
    };
    let n = ds.manifest.shards_of(&split).count();
    let pb = bar(n, "evaluating");
    let ev = egopm::eval::stage1_eval(&models, blind_model.as_ref(), &tok, &ds, &split, window.spec(), max_windows, |d, _| {
        pb.set_position(d as u64)
    })?;
    pb.finish_and_clear();
    println!("Stage I on the {} split of {} (first hand box; t=2 from t=0,1; t=3 from t=1 and predicted t=2)", split, data.data.display());
    print!("{ev}");
    Ok(())
}

fn eval_stage2(a: EvalStage2Args) -> Result<()> {
    let EvalStage2Args { data, split, stage1, weights, clip, tokenizer, max_windows, sheet, sheet_windows, steer_windows, steer_sheet, strength, no_metrics, seeds, guidance, window } = a;
    let guidance = guidance.as_deref().map(parse_guidance).transpose()?;
    let ds = Dataset::open(&data.data)?;
    check_splits(&ds, std::slice::from_ref(&split))?;
    let tok = egopm::model::tokenizer::TextTokenizer::from_file(&tokenizer)?;
    let s1 = egopm::model::stage1::StageOne::from_bytes(&read(&stage1)?, &stage1.display().to_string())?;
    s1.check_tokenizer(&tok)?;
    let clip_m = egopm::model::clip::Clip::from_bytes(&read(&clip)?, &clip.display().to_string())?;
    let mut models = Vec::new();
    for w in &weights {
        let (name, rest) = match w.split_once('=') {
            Some((n, f)) => (Some(n.to_string()), f.to_string()),
            None => (None, w.clone()),
        };
        let (file, steps) = match rest.rsplit_once('@') {
            Some((f, k)) => (PathBuf::from(f), Some(k.parse::<usize>().map_err(|_| Error::Invalid(format!("--weights {w}: STEPS after @ must be a number")))?)),
            None => (PathBuf::from(&rest), None),
        };
        let mut s2 = egopm::model::stage2::StageTwo::from_bytes(&read(&file)?, &file.display().to_string())?;
        if let Some(x) = strength {
            if !(x > 0.0 && x <= 1.0) {
                return Err(Error::Invalid(format!("--strength {x}: give a fraction in (0, 1]")));
            }
            s2.cfg.strength = x;
        }
        if let Some([a, t]) = guidance {
            (s2.cfg.guidance_action, s2.cfg.guidance_text) = (a, t);
        }
        let steps = steps.unwrap_or(s2.cfg.steps);
        let name = name.unwrap_or_else(|| file.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default());
        let k = egopm::pipeline::scheduler_steps(steps, s2.cfg.strength);
        models.push((name, s2, steps, k));
    }
    let rows: Vec<(String, egopm::model::stage2::StageTwo, usize)> = models.into_iter().map(|(n, s, steps, _)| (n, s, steps)).collect();
    let (_, first, steps0) = rows.first().ok_or_else(|| Error::Invalid("give --weights".into()))?;
    if let Some(p) = &sheet {
        let img = egopm::eval::stage2_sheet(&s1, first, *steps0, &tok, &ds, &split, window.spec(), sheet_windows)?;
        img.save(p)?;
        println!("wrote {}", p.display());
    }
    if let Some(n) = steer_windows {
        let shifts = [[0.0, 0.0], [0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]];
        let st = egopm::eval::steering(&s1, first, *steps0, &tok, &ds, &split, window.spec(), n, &shifts, 6)?;
        println!("Steering: Stage I's t=2 boxes moved before Stage II draws t=2; the gripper located in the drawn frame by matching its look in t=1");
        print!("{st}");
        if let Some(p) = &steer_sheet {
            st.sheet.save(p)?;
            println!("wrote {}", p.display());
        }
    }
    if no_metrics {
        return Ok(());
    }
    let n = ds.manifest.shards_of(&split).count();
    let pb = bar(n, "evaluating");
    let ev = egopm::eval::stage2_eval(&s1, &rows, &clip_m, &tok, &ds, &split, window.spec(), max_windows, seeds, |d, _| pb.set_position(d as u64))?;
    pb.finish_and_clear();
    println!("Stage II on the {} split of {} (t=2 from t=0,1; t=3 from t=1 and the drawn t=2; steps = the schedule's, strength as configured)", split, data.data.display());
    print!("{ev}");
    Ok(())
}

fn eval_clip(a: EvalClipArgs) -> Result<()> {
    let EvalClipArgs { data, split, weights, tokenizer } = a;
    let ds = Dataset::open(&data.data)?;
    check_splits(&ds, std::slice::from_ref(&split))?;
    let model = egopm::model::clip::Clip::from_bytes(&read(&weights)?, &weights.display().to_string())?;
    let tok = egopm::model::tokenizer::TextTokenizer::from_file(&tokenizer)?;
    let n = ds.manifest.shards_of(&split).count();
    let pb = bar(n, "evaluating");
    let zs = egopm::eval::clip_zero_shot(&model, &tok, &ds, &split, |d, _| pb.set_position(d as u64))?;
    pb.finish_and_clear();
    println!("CLIP zero-shot task accuracy, {} split of {} ({})", split, data.data.display(), weights.display());
    print!("{zs}");
    Ok(())
}

fn data_stats(a: DataStatsArgs) -> Result<()> {
    let DataStatsArgs { data, splits, window } = a;
    let ds = Dataset::open(&data.data)?;
    check_splits(&ds, &splits)?;
    let n = ds.manifest.shards.iter().filter(|s| splits.is_empty() || splits.contains(&s.split)).count();
    let pb = bar(n, "reading shards");
    let st = stats::dataset_stats(&ds, &splits, window.spec(), |done, _| pb.set_position(done as u64))?;
    pb.finish_and_clear();
    println!("dataset: {} ({})", data.data.display(), ds.manifest.generator_version);
    print!("{st}");
    Ok(())
}

fn data_sheet(a: DataSheetArgs) -> Result<()> {
    let DataSheetArgs { data, episode, windows, splits, task, seed, cols, window, out } = a;
    let ds = Dataset::open(&data.data)?;
    check_splits(&ds, &splits)?;
    let img = match (episode, windows) {
        (Some(id), _) => {
            let (si, ei) = ds.find_episode(&id)?;
            let shard = ds.load_shard(si)?;
            sheet::episode_sheet(&ds, &shard, ei, cols)?
        }
        (None, Some(n)) => {
            if !(1..=MAX_SHEET_WINDOWS).contains(&n) {
                return Err(Error::Invalid(format!("--windows must be 1..={MAX_SHEET_WINDOWS}")));
            }
            let spec = window.spec();
            let m = &ds.manifest;
            if let Some(t) = &task {
                if m.task(t).is_none() {
                    return Err(Error::Invalid(format!("no task {t:?} in this dataset")));
                }
            }
            let chosen: Vec<usize> = (0..m.shards.len())
                .filter(|&i| splits.is_empty() || splits.contains(&m.shards[i].split))
                .filter(|&i| task.as_ref().is_none_or(|t| &m.shards[i].task == t))
                .collect();
            let pb = bar(chosen.len(), "reading headers");
            let mut all = Vec::new();
            for &i in &chosen {
                all.extend(spec.windows_of(&ds.shard_episodes(i)?, i, m.episode.frame_skip)?);
                pb.inc(1);
            }
            pb.finish_and_clear();
            if all.is_empty() {
                return Err(Error::Invalid("no windows match (episodes too short for this stride?)".into()));
            }
            let picked = window::sample(&all, n, seed);
            let mut need: Vec<usize> = picked.iter().map(|w| w.shard).collect();
            need.sort_unstable();
            need.dedup();
            let pb = bar(need.len(), "reading shards");
            let mut shards = Vec::new();
            for i in need {
                shards.push((i, ds.load_shard(i)?));
                pb.inc(1);
            }
            pb.finish_and_clear();
            sheet::window_sheet(&ds, &shards, &picked)?
        }
        (None, None) => {
            return Err(Error::Invalid("say what to draw: --episode split/task/seed or --windows N".into()))
        }
    };
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io { path: dir.into(), source: e })?;
    }
    img.save(&out)?;
    println!("wrote {} ({}x{})", out.display(), img.width(), img.height());
    Ok(())
}

pub fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// "ACTION,TEXT" guidance scales, each in [0, 20].
/// Parses `--action-boxes`: one group per predicted state (at most
/// `states`), each empty, `-`, or 4 or 8 numbers.
fn parse_action_boxes(s: &str, states: usize) -> Result<Vec<Option<Vec<[f32; 4]>>>> {
    let groups: Vec<&str> = s.split(';').collect();
    if groups.len() > states {
        return Err(Error::Invalid(format!(
            "--action-boxes has {} groups but {states} states are predicted (t=2 … t={}); give one group per state",
            groups.len(),
            states + 1
        )));
    }
    groups
        .iter()
        .enumerate()
        .map(|(k, g)| {
            let g = g.trim();
            if g.is_empty() || g == "-" {
                return Ok(None);
            }
            let v: Vec<f32> = g
                .split(',')
                .map(|x| x.trim().parse::<f32>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| Error::Invalid(format!("--action-boxes: {g:?} is not a list of numbers")))?;
            if v.len() % 4 != 0 || v.len() > 8 {
                return Err(Error::Invalid(format!("--action-boxes: t={} has {} numbers; give 4 per box (x0,y0,x1,y1), at most 2 boxes", k + 2, v.len())));
            }
            let boxes: Vec<[f32; 4]> = v.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
            egopm::model::stage1::Action { boxes: boxes.clone(), robot_state: None }
                .validate()
                .map_err(|e| Error::Invalid(format!("--action-boxes: t={}: {e}", k + 2)))?;
            Ok(Some(boxes))
        })
        .collect()
}

/// A rollout's exports: the last input frame and every drawn state with its
/// boxes and label, as an animated GIF (half a second a state) and a strip.
fn write_rollout(out: &std::path::Path, last: &[u8], drawn: &[&[u8]], states: &[egopm::model::stage1::StatePrediction], size: u32) -> Result<()> {
    let files = egopm::render::draw::rollout_files(last, drawn, states, size)?;
    for (name, bytes) in [("rollout-strip.png", &files.strip_png), ("rollout.gif", &files.gif)] {
        let path = out.join(name);
        std::fs::write(&path, bytes).map_err(|e| Error::Io { path: path.clone(), source: e })?;
    }
    Ok(())
}

/// Parses `--robot-state`: two groups of four numbers separated by `;`.
fn parse_robot_states(s: &str) -> Result<[[f32; 4]; 2]> {
    let bad = || Error::Invalid(format!("--robot-state {s:?}: give the two frames' states \"x,y,z,gripper;x,y,z,gripper\""));
    let groups: Vec<[f32; 4]> = s
        .split(';')
        .map(|g| {
            let v: Vec<f32> = g.split(',').map(|x| x.trim().parse::<f32>().map_err(|_| bad())).collect::<Result<_>>()?;
            let v: [f32; 4] = v.try_into().map_err(|_| bad())?;
            if v.iter().all(|x| x.is_finite()) { Ok(v) } else { Err(bad()) }
        })
        .collect::<Result<_>>()?;
    groups.try_into().map_err(|_| bad())
}

fn parse_guidance(s: &str) -> Result<[f64; 2]> {
    let bad = || Error::Invalid(format!("--guidance {s:?}: give two scales \"ACTION,TEXT\" between 0 and 20, e.g. 2,1"));
    let v: Vec<f64> = s.split(',').map(|x| x.trim().parse::<f64>().map_err(|_| bad())).collect::<Result<_>>()?;
    match v[..] {
        [a, t] if [a, t].iter().all(|x| x.is_finite() && (0.0..=20.0).contains(x)) => Ok([a, t]),
        _ => Err(bad()),
    }
}

/// Gives the GPU loaders (Vulkan, EGL) the runtime directory they look for:
/// without one they print "XDG_RUNTIME_DIR is invalid or not set" on every
/// start although the offscreen drawing needs none. A private directory in
/// the temporary one, made only when the variable names no directory.
fn runtime_dir() {
    let ok = std::env::var_os("XDG_RUNTIME_DIR").map(std::path::PathBuf::from).is_some_and(|p| p.is_dir());
    if ok {
        return;
    }
    let dir = std::env::temp_dir().join(format!("egopm-runtime-{}", std::env::var("USER").unwrap_or_default()));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}
