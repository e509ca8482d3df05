//! Finding and starting ONNX Runtime, and building sessions with the configured
//! execution provider.
//!
//! The library is opened at run time (`ort`'s `load-dynamic`), from the first of:
//! 1. `NnConfig::ort_dylib` (the edge's configuration, `--ort-dylib`);
//! 2. the `ORT_DYLIB_PATH` environment variable;
//! 3. the project's setup cache: `.cache/venv/lib/python3*/site-packages/onnxruntime/capi/
//!    libonnxruntime.so*` in the working directory, the executable's folder or any folder
//!    above them (`cargo xtask setup` installs the PyPI wheel `onnxruntime==1.31.1` there).
//!
//! A process loads one library: the first successful [`Runtime::start`] fixes it, later
//! calls reuse it (a failed attempt is not remembered). When none is found, every request for a network fails with
//! [`NnError::Unavailable`], which lists the places tried and says to run
//! `cargo xtask setup`; the classic methods need none of this.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

use ort::ep::ExecutionProvider as _;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;

/// Errors of the network path; each says what to do.
#[derive(Debug, Clone, thiserror::Error)]
#[non_exhaustive]
pub enum NnError {
    #[error("ONNX Runtime is not available: {reason}. Tried: {tried}. Install it with `cargo xtask setup` (PyPI wheel onnxruntime==1.31.1 into .cache/venv), or point ORT_DYLIB_PATH / --ort-dylib at libonnxruntime.so; the classic methods (demosaic bilinear/wb/ppid/ppi-ratio, disparity classic) need no runtime")]
    Unavailable { reason: String, tried: String },
    #[error("execution provider {provider} is not available in the loaded ONNX Runtime ({runtime}): install an ONNX Runtime build with it (e.g. the onnxruntime-gpu wheel on a GPU edge box) or set provider = \"cpu\"")]
    Provider { provider: String, runtime: String },
    #[error("model {path}: {message}")]
    Model { path: PathBuf, message: String },
    #[error("model {path} does not follow its contract: {message}")]
    Contract { path: PathBuf, message: String },
    #[error("running {model}: {message}")]
    Run { model: String, message: String },
    #[error("{0}")]
    Input(String),
}

/// Where a network runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Provider {
    /// ONNX Runtime's CPU provider (the default; what these machines have).
    #[default]
    Cpu,
    /// NVIDIA CUDA (needs an ONNX Runtime built with it, e.g. the onnxruntime-gpu wheel).
    Cuda,
    /// NVIDIA TensorRT, with CUDA behind it for unsupported nodes.
    Tensorrt,
}

impl std::str::FromStr for Provider {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "cpu" => Ok(Provider::Cpu),
            "cuda" => Ok(Provider::Cuda),
            "tensorrt" | "trt" => Ok(Provider::Tensorrt),
            _ => Err(format!("unknown execution provider {s:?} (known: cpu, cuda, tensorrt)")),
        }
    }
}

impl Provider {
    pub fn name(self) -> &'static str {
        match self {
            Provider::Cpu => "CPU",
            Provider::Cuda => "CUDA",
            Provider::Tensorrt => "TensorRT",
        }
    }
}

/// How the networks run.
#[derive(Clone, Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NnConfig {
    /// Path of `libonnxruntime.so` (before `ORT_DYLIB_PATH` and the setup cache).
    pub ort_dylib: Option<PathBuf>,
    #[serde(default)]
    pub provider: Provider,
    /// CUDA / TensorRT device.
    #[serde(default)]
    pub device_id: i32,
    /// Threads inside one network run (0: the machine's cores).
    #[serde(default)]
    pub intra_threads: usize,
    /// Folder holding `<model>/model.onnx` (default: `models/` found like the setup cache).
    pub models_dir: Option<PathBuf>,
}

/// The loaded ONNX Runtime of this process.
#[derive(Clone, Debug)]
pub struct RuntimeInfo {
    pub path: PathBuf,
    pub version: String,
    pub build: String,
}

struct Loaded {
    info: RuntimeInfo,
    env: ort::environment::Environment,
}

/// The loaded library; a failed attempt is not kept, so a later call with a better
/// configuration may still succeed.
static LOADED: OnceLock<Arc<Loaded>> = OnceLock::new();
static START: Mutex<()> = Mutex::new(());

/// Folders to search for the setup cache and `models/`: the working directory, the
/// executable's folder, and every folder above them.
fn search_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    let mut push_up = |p: Option<PathBuf>| {
        let mut cur = p;
        while let Some(d) = cur {
            if !roots.contains(&d) {
                roots.push(d.clone());
            }
            cur = d.parent().map(Path::to_path_buf);
        }
    };
    push_up(std::env::current_dir().ok());
    push_up(
        std::env::current_exe()
            .ok()
            .and_then(|e| e.parent().map(Path::to_path_buf)),
    );
    roots
}

/// `libonnxruntime.so*` files of the setup cache under `root`, newest name last.
fn cache_libraries(root: &Path) -> Vec<PathBuf> {
    let lib = root.join(".cache/venv/lib");
    let mut found = Vec::new();
    let Ok(pythons) = std::fs::read_dir(&lib) else {
        return found;
    };
    for py in pythons.flatten() {
        let capi = py.path().join("site-packages/onnxruntime/capi");
        if let Ok(files) = std::fs::read_dir(&capi) {
            for f in files.flatten() {
                let name = f.file_name().to_string_lossy().to_string();
                if name.starts_with("libonnxruntime.so") {
                    found.push(f.path());
                }
            }
        }
    }
    found.sort();
    found
}

/// The library candidates in search order, with a label each for messages.
fn candidates(config: &NnConfig) -> Vec<(String, PathBuf)> {
    let mut c = Vec::new();
    if let Some(p) = &config.ort_dylib {
        c.push(("configured ort_dylib".to_string(), p.clone()));
    }
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH") {
        c.push(("ORT_DYLIB_PATH".to_string(), PathBuf::from(p)));
    }
    for root in search_roots() {
        if let Some(p) = cache_libraries(&root).pop() {
            c.push(("setup cache".to_string(), p));
            break;
        }
    }
    c
}

fn version_of(path: &Path, build: &str) -> String {
    // The wheel names the file libonnxruntime.so.1.31.1; the build string says
    // `git-branch=rel-1.31.1` on release builds.
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    if let Some(v) = name.strip_prefix("libonnxruntime.so.") {
        if !v.is_empty() {
            return v.to_string();
        }
    }
    build
        .split(|c: char| c == ',' || c.is_whitespace())
        .find_map(|t| t.strip_prefix("git-branch=rel-"))
        .unwrap_or("unknown")
        .to_string()
}

fn load(config: &NnConfig) -> Result<Arc<Loaded>, NnError> {
    let cands = candidates(config);
    let tried = if cands.is_empty() {
        "no --ort-dylib, no ORT_DYLIB_PATH, no .cache/venv with the onnxruntime wheel above the working directory or the executable".to_string()
    } else {
        cands
            .iter()
            .map(|(l, p)| format!("{l} {}", p.display()))
            .collect::<Vec<_>>()
            .join("; ")
    };
    let Some((label, path)) = cands.into_iter().next() else {
        return Err(NnError::Unavailable {
            reason: "no library found".into(),
            tried,
        });
    };
    if !path.is_file() {
        return Err(NnError::Unavailable {
            reason: format!("{label} {} does not exist", path.display()),
            tried,
        });
    }
    let builder = ort::init_from(&path).map_err(|e| NnError::Unavailable {
        reason: format!("loading {}: {e}", path.display()),
        tried: tried.clone(),
    })?;
    let env = builder
        .with_name("specfuse")
        .build()
        .map_err(|e| NnError::Unavailable {
            reason: format!("starting the environment of {}: {e}", path.display()),
            tried,
        })?;
    let build = ort::info().to_string();
    let version = version_of(&path, &build);
    Ok(Arc::new(Loaded {
        info: RuntimeInfo { path, version, build },
        env,
    }))
}

/// A started ONNX Runtime and the settings sessions are built with.
#[derive(Clone)]
pub struct Runtime {
    loaded: Arc<Loaded>,
    config: NnConfig,
}

impl std::fmt::Debug for Runtime {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Runtime")
            .field("info", &self.loaded.info)
            .field("config", &self.config)
            .finish()
    }
}

impl Runtime {
    /// Loads ONNX Runtime (once per process) and checks that the configured execution
    /// provider exists in it.
    pub fn start(config: &NnConfig) -> Result<Runtime, NnError> {
        let _guard = START.lock().unwrap_or_else(|e| e.into_inner());
        let loaded = match LOADED.get() {
            Some(l) => l.clone(),
            None => {
                let l = load(config)?;
                let _ = LOADED.set(l.clone());
                l
            }
        };
        let rt = Runtime {
            loaded,
            config: config.clone(),
        };
        let available = match config.provider {
            Provider::Cpu => Ok(true),
            Provider::Cuda => ort::ep::CUDA::is_available(),
            Provider::Tensorrt => ort::ep::TensorRT::is_available(),
        };
        if !available.unwrap_or(false) {
            return Err(NnError::Provider {
                provider: config.provider.name().into(),
                runtime: rt.describe_runtime(),
            });
        }
        Ok(rt)
    }

    pub fn info(&self) -> &RuntimeInfo {
        &self.loaded.info
    }

    pub fn config(&self) -> &NnConfig {
        &self.config
    }

    fn describe_runtime(&self) -> String {
        format!(
            "ONNX Runtime {} from {}",
            self.loaded.info.version,
            self.loaded.info.path.display()
        )
    }

    /// One line for the start-up log: version, library, execution provider, threads.
    pub fn describe(&self) -> String {
        let device = match self.config.provider {
            Provider::Cpu => String::new(),
            Provider::Cuda | Provider::Tensorrt => format!(" on device {}", self.config.device_id),
        };
        format!(
            "{}, execution provider {}{device}, {} intra-op thread(s)",
            self.describe_runtime(),
            self.config.provider.name(),
            self.intra_threads()
        )
    }

    pub fn intra_threads(&self) -> usize {
        if self.config.intra_threads > 0 {
            self.config.intra_threads
        } else {
            std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
        }
    }

    /// A copy of this runtime whose sessions use `threads` intra-op threads (e.g. one each
    /// for two sessions that run side by side).
    pub fn with_intra_threads(&self, threads: usize) -> Runtime {
        let mut r = self.clone();
        r.config.intra_threads = threads.max(1);
        r
    }

    /// The folder that holds `<model>/model.onnx`: the configured one, `SPECFUSE_MODELS`,
    /// or the first `models/` with a model in it above the working directory or the
    /// executable.
    pub fn models_dir(&self) -> Option<PathBuf> {
        models_dir(&self.config)
    }

    /// Whether the models come from the repository's own `models/` (the committed weights),
    /// however that folder was named (default search, `SPECFUSE_MODELS` or the config).
    pub fn uses_repository_models(&self) -> bool {
        let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
            (Ok(a), Ok(b)) => a == b,
            _ => a == b,
        };
        match (self.models_dir(), repository_models_dir()) {
            (Some(used), Some(repo)) => same(&used, &repo),
            _ => false,
        }
    }

    /// Builds a session for `path` (optimised, with the configured provider).
    pub fn session(&self, path: &Path) -> Result<Session, NnError> {
        let model_err = |m: String| NnError::Model {
            path: path.to_path_buf(),
            message: m,
        };
        if !path.is_file() {
            return Err(model_err(
                "no such file (models come with the repository under models/<name>/model.onnx; `cargo xtask train <name>` rebuilds one)".into(),
            ));
        }
        let b = Session::builder(&self.loaded.env).map_err(|e| model_err(e.to_string()))?;
        let b = b
            // ORT_ENABLE_ALL (ort's `Level3` is ORT_ENABLE_LAYOUT): the CNN demosaicing ran 25-30 %
            // faster with it, outputs bit-identical.
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(|e| model_err(e.to_string()))?
            .with_intra_threads(self.intra_threads())
            .map_err(|e| model_err(e.to_string()))?
            // The pipeline runs its own stages between network calls on the same cores: idle
            // intra-op threads must not spin-wait for the next call on them.
            .with_intra_op_spinning(false)
            .map_err(|e| model_err(e.to_string()))?;
        let mut b = match self.config.provider {
            Provider::Cpu => b,
            Provider::Cuda => b
                .with_execution_providers([ort::ep::CUDA::default()
                    .with_device_id(self.config.device_id)
                    .build()
                    .error_on_failure()])
                .map_err(|e| model_err(format!("registering CUDA: {e}")))?,
            Provider::Tensorrt => b
                .with_execution_providers([
                    ort::ep::TensorRT::default()
                        .with_device_id(self.config.device_id)
                        .build()
                        .error_on_failure(),
                    ort::ep::CUDA::default()
                        .with_device_id(self.config.device_id)
                        .build()
                        .error_on_failure(),
                ])
                .map_err(|e| model_err(format!("registering TensorRT: {e}")))?,
        };
        b.commit_from_file(path).map_err(|e| model_err(e.to_string()))
    }
}

/// See [`Runtime::models_dir`]; usable without a runtime (to name a missing model).
pub fn models_dir(config: &NnConfig) -> Option<PathBuf> {
    if let Some(d) = &config.models_dir {
        return Some(d.clone());
    }
    if let Some(d) = std::env::var_os("SPECFUSE_MODELS") {
        return Some(PathBuf::from(d));
    }
    repository_models_dir()
}

/// The first `models/` with a model in it above the working directory or the executable:
/// the repository's.
fn repository_models_dir() -> Option<PathBuf> {
    search_roots()
        .into_iter()
        .map(|r| r.join("models"))
        .find(|m| m.join("README.md").is_file() || m.join("demosaic_vis16").is_dir())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn provider_names_parse() {
        assert_eq!("cpu".parse::<Provider>(), Ok(Provider::Cpu));
        assert_eq!("CUDA".parse::<Provider>(), Ok(Provider::Cuda));
        assert_eq!("trt".parse::<Provider>(), Ok(Provider::Tensorrt));
        assert!("npu".parse::<Provider>().unwrap_err().contains("cpu, cuda, tensorrt"));
    }

    #[test]
    fn version_from_file_name_or_build_string() {
        assert_eq!(version_of(Path::new("/x/libonnxruntime.so.1.31.1"), ""), "1.31.1");
        assert_eq!(
            version_of(
                Path::new("/x/libonnxruntime.so"),
                "ORT Build Info: git-branch=rel-1.31.1, git-commit-id=abc"
            ),
            "1.31.1"
        );
    }
}
