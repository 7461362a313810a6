//! The `egopm` command-line tool.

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
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Zero-shot task accuracy of the CLIP (Φ_V, ψ): for each frame, which
    /// task's canonical instruction scores highest.
    Clip {
        #[command(flatten)]
        data: DataArgs,
        /// Split to evaluate on.
        #[arg(long, default_value = "test")]
        split: String,
        /// CLIP weights (safetensors from `python -m train.clip_train`).
        #[arg(long, default_value = "assets/clip.safetensors")]
        weights: PathBuf,
        /// Tokenizer.
        #[arg(long, default_value = "assets/tokenizer.json")]
        tokenizer: PathBuf,
    },
}

#[derive(Subcommand)]
enum DataCommand {
    /// Per-task statistics: episodes, frames, expert success, box size and motion.
    Stats {
        #[command(flatten)]
        data: DataArgs,
        /// Only these splits (repeatable; default: all).
        #[arg(long = "split")]
        splits: Vec<String>,
        #[command(flatten)]
        window: WindowArgs,
    },
    /// Draw a PNG contact sheet of one episode or of random windows, with
    /// boxes, phase and narration, to check labels by eye.
    Sheet {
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
    },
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

fn read(path: &std::path::Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Error::Invalid(format!("{}: no such file", path.display())),
        _ => Error::Io { path: path.into(), source: e },
    })
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Eval(EvalCommand::Clip { data, split, weights, tokenizer }) => {
            let ds = Dataset::open(&data.data)?;
            check_splits(&ds, std::slice::from_ref(&split))?;
            let model = egopm::clip::Clip::from_bytes(&read(&weights)?, &weights.display().to_string())?;
            let tok = egopm::tokenizer::TextTokenizer::from_file(&tokenizer)?;
            let n = ds.manifest.shards_of(&split).count();
            let pb = bar(n, "evaluating");
            let zs = egopm::eval::clip_zero_shot(&model, &tok, &ds, &split, |d, _| pb.set_position(d as u64))?;
            pb.finish_and_clear();
            println!("CLIP zero-shot task accuracy, {} split of {} ({})", split, data.data.display(), weights.display());
            print!("{zs}");
            Ok(())
        }
        Command::Data(DataCommand::Stats { data, splits, window }) => {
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
        Command::Data(DataCommand::Sheet { data, episode, windows, splits, task, seed, cols, window, out }) => {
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
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
