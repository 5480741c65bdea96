//! ONNX Runtime set-up: loading the shared library, one environment with a global thread pool,
//! execution-provider selection, and a session wrapper whose runs make no Rust heap allocation.
//!
//! The library is loaded at run time (`ort`'s `load-dynamic`), from, in order:
//! 1. [`OrtConfig::library_path`], when set;
//! 2. the `MOSAIC_ORT_LIB` environment variable;
//! 3. `.ort/libonnxruntime.so.1.32.0` in the current directory or any ancestor of it or of the
//!    executable (where `scripts/setup.sh` puts it).
//!
//! A missing or unusable library is an [`Error::OrtLibrary`] that names the path and the fix.
//! ONNX Runtime is loaded once per process; a second initialisation must name the same library.

use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use ort::session::{OutputSelector, RunOptions, Session, SessionInputValue};
use ort::value::Tensor;

use crate::Error;

/// File name the setup script places under `.ort/`.
pub const ORT_LIB_FILE: &str = "libonnxruntime.so.1.32.0";
/// Environment variable that overrides the library location.
pub const ORT_LIB_ENV: &str = "MOSAIC_ORT_LIB";

/// Which execution provider runs the graphs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Provider {
    /// The default CPU provider.
    #[default]
    Cpu,
    /// NVIDIA CUDA (needs an ONNX Runtime build with CUDA, e.g. JetPack's); failure is an error.
    Cuda { device_id: i32 },
    /// NVIDIA TensorRT (needs a TensorRT-enabled build); failure is an error.
    TensorRt { device_id: i32 },
}

impl std::str::FromStr for Provider {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self, Error> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda { device_id: 0 }),
            "tensorrt" => Ok(Self::TensorRt { device_id: 0 }),
            other => Err(Error::Config(format!("unknown execution provider `{other}` (cpu, cuda, tensorrt)"))),
        }
    }
}

/// ONNX Runtime configuration.
#[derive(Debug, Clone)]
pub struct OrtConfig {
    /// Explicit path of `libonnxruntime.so`; `None` searches as described in the module doc.
    pub library_path: Option<PathBuf>,
    /// Threads of the environment-wide intra-op pool (1 or 2 on a 2-core board).
    pub intra_threads: usize,
    /// Whether pool threads spin while waiting (lower latency, burns a core). Off by default.
    pub spinning: bool,
    /// Execution provider.
    pub provider: Provider,
}

impl Default for OrtConfig {
    fn default() -> Self {
        Self { library_path: None, intra_threads: 1, spinning: false, provider: Provider::Cpu }
    }
}

/// Finds the library: explicit path, then `MOSAIC_ORT_LIB`, then `.ort/` in ancestors of the
/// current directory and of the executable. Returns the first candidate that exists, or the most
/// specific candidate (for the error message) when none does.
pub fn resolve_library(explicit: Option<&Path>) -> PathBuf {
    if let Some(p) = explicit {
        return p.to_path_buf();
    }
    if let Some(p) = std::env::var_os(ORT_LIB_ENV) {
        return PathBuf::from(p);
    }
    let mut roots: Vec<PathBuf> = Vec::new();
    if let Ok(cwd) = std::env::current_dir() {
        roots.push(cwd);
    }
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            roots.push(dir.to_path_buf());
        }
    }
    let mut first: Option<PathBuf> = None;
    for root in &roots {
        for dir in root.ancestors() {
            let cand = dir.join(".ort").join(ORT_LIB_FILE);
            if cand.is_file() {
                return cand;
            }
            first.get_or_insert(cand);
        }
    }
    first.unwrap_or_else(|| PathBuf::from(".ort").join(ORT_LIB_FILE))
}

static LOADED: OnceLock<PathBuf> = OnceLock::new();
static LOAD_LOCK: Mutex<()> = Mutex::new(());
/// ONNX Runtime allows one environment per process: the first [`OrtRuntime::new`] creates it,
/// later calls with the same settings share it.
static ENV: Mutex<Option<(EnvKey, ort::environment::Environment)>> = Mutex::new(None);

/// The settings fixed by the process-wide environment.
#[derive(Debug, Clone, PartialEq)]
struct EnvKey {
    library: PathBuf,
    intra_threads: usize,
    spinning: bool,
    provider: Provider,
}

/// Loads the library once per process and returns a builder for the environment.
fn load_library(path: &Path) -> Result<ort::environment::EnvironmentBuilder, Error> {
    let _guard = LOAD_LOCK.lock().map_err(|_| Error::Config("ONNX Runtime loader lock poisoned".into()))?;
    if let Some(done) = LOADED.get() {
        if done == path {
            return Ok(ort::init());
        }
        return Err(Error::OrtLibrary {
            path: path.to_path_buf(),
            reason: format!("this process already loaded ONNX Runtime from {}", done.display()),
        });
    }
    if !path.is_file() {
        return Err(Error::OrtLibrary { path: path.to_path_buf(), reason: "file not found".into() });
    }
    let builder =
        ort::init_from(path).map_err(|e| Error::OrtLibrary { path: path.to_path_buf(), reason: e.to_string() })?;
    let _ = LOADED.set(path.to_path_buf());
    Ok(builder)
}

/// A loaded ONNX Runtime with its environment (global thread pool, providers).
#[derive(Debug)]
pub struct OrtRuntime {
    env: ort::environment::Environment,
    config: OrtConfig,
    library: PathBuf,
}

impl OrtRuntime {
    /// Loads the library and builds the environment.
    pub fn new(config: OrtConfig) -> Result<Self, Error> {
        if !(1..=16).contains(&config.intra_threads) {
            return Err(Error::Config(format!("intra_threads must be 1..=16, got {}", config.intra_threads)));
        }
        let library = resolve_library(config.library_path.as_deref());
        let key = EnvKey {
            library: library.clone(),
            intra_threads: config.intra_threads,
            spinning: config.spinning,
            provider: config.provider,
        };
        let mut slot = ENV.lock().map_err(|_| Error::Config("ONNX Runtime environment lock poisoned".into()))?;
        if let Some((k, env)) = slot.as_ref() {
            if *k == key {
                return Ok(Self { env: env.clone(), config, library });
            }
            return Err(Error::Config(format!(
                "this process already created its ONNX Runtime environment with {:?}; asked for {:?}",
                k, key
            )));
        }
        let builder = load_library(&library)?;
        let pool = ort::environment::GlobalThreadPoolOptions::default()
            .with_intra_threads(config.intra_threads)
            .and_then(|p| p.with_inter_threads(1))
            .and_then(|p| p.with_spin_control(config.spinning))
            .map_err(|e| Error::ort("global thread pool options", e))?;
        let mut builder = builder.with_name("mosaic-imu-edge").with_global_thread_pool(pool);
        if let Some(ep) = provider_dispatch(config.provider) {
            builder = builder.with_execution_providers([ep]);
        }
        let env = builder.build().map_err(|e| Error::ort("creating the environment", e))?;
        *slot = Some((key, env.clone()));
        Ok(Self { env, config, library })
    }

    /// The library this runtime loaded.
    pub fn library(&self) -> &Path {
        &self.library
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &OrtConfig {
        &self.config
    }

    /// Opens a graph file as a session using the environment's thread pool and provider.
    pub fn session(&self, file: &Path) -> Result<Session, Error> {
        let ctx = |what: &str| format!("{}: {what}", file.display());
        let mut b = Session::builder(&self.env)
            .map_err(|e| Error::ort(ctx("session builder"), e))?
            .with_optimization_level(ort::session::builder::GraphOptimizationLevel::All)
            .map_err(|e| Error::ort(ctx("optimisation level"), e))?;
        if let Some(ep) = provider_dispatch(self.config.provider) {
            b = b
                .with_execution_providers([ep])
                .map_err(|e| Error::ort(ctx("registering the execution provider"), e))?;
        }
        b.commit_from_file(file).map_err(|e| Error::ort(ctx("loading the graph"), e))
    }
}

fn provider_dispatch(p: Provider) -> Option<ort::ep::ExecutionProviderDispatch> {
    match p {
        Provider::Cpu => None,
        Provider::Cuda { device_id } => {
            Some(ort::ep::CUDA::default().with_device_id(device_id).build().error_on_failure())
        }
        Provider::TensorRt { device_id } => {
            Some(ort::ep::TensorRT::default().with_device_id(device_id).build().error_on_failure())
        }
    }
}

/// One tensor as the ONNX graph declares it: (name, shape with -1 for a dynamic axis,
/// element type is float32).
pub type DeclaredTensor = (String, Vec<i64>, bool);

/// A graph with its input tensors and preallocated outputs, all created once.
///
/// [`GraphRunner::run`] writes nothing but the tensors' contents: the steady state makes no Rust
/// heap allocation (checked by the `no_alloc` tests).
pub struct GraphRunner {
    name: String,
    session: Session,
    inputs: Vec<Tensor<f32>>,
    input_names: Vec<String>,
    output_names: Vec<String>,
    output_lens: Vec<usize>,
    options: RunOptions<ort::session::HasSelectedOutputs>,
}

impl std::fmt::Debug for GraphRunner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GraphRunner")
            .field("name", &self.name)
            .field("inputs", &self.input_names)
            .field("outputs", &self.output_names)
            .finish()
    }
}

impl GraphRunner {
    /// Creates the runner; `inputs` and `outputs` are (name, shape) in the graph's order.
    pub fn new(
        rt: &OrtRuntime,
        name: &str,
        file: &Path,
        inputs: &[(String, Vec<usize>)],
        outputs: &[(String, Vec<usize>)],
    ) -> Result<Self, Error> {
        if inputs.len() > 6 || outputs.len() > 4 {
            return Err(Error::Contract(format!(
                "{name}: {} inputs / {} outputs exceed the allocation-free limits (6 / 4)",
                inputs.len(),
                outputs.len()
            )));
        }
        let session = rt.session(file)?;
        let mut tensors = Vec::with_capacity(inputs.len());
        for (n, shape) in inputs {
            let len: usize = shape.iter().product();
            let t = Tensor::from_array((shape.clone(), vec![0f32; len].into_boxed_slice()))
                .map_err(|e| Error::ort(format!("{name}: allocating input `{n}`"), e))?;
            tensors.push(t);
        }
        let mut selector = OutputSelector::no_default();
        let mut output_lens = Vec::with_capacity(outputs.len());
        for (n, shape) in outputs {
            let len: usize = shape.iter().product();
            let t = Tensor::from_array((shape.clone(), vec![0f32; len].into_boxed_slice()))
                .map_err(|e| Error::ort(format!("{name}: allocating output `{n}`"), e))?;
            selector = selector.with(n.clone()).preallocate(n.clone(), t);
            output_lens.push(len);
        }
        let options =
            RunOptions::new().map_err(|e| Error::ort(format!("{name}: run options"), e))?.with_outputs(selector);
        Ok(Self {
            name: name.to_string(),
            session,
            inputs: tensors,
            input_names: inputs.iter().map(|(n, _)| n.clone()).collect(),
            output_names: outputs.iter().map(|(n, _)| n.clone()).collect(),
            output_lens,
            options,
        })
    }

    /// Graph name (e.g. `encoder`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Mutable view of input `i`'s data (row-major, as its shape says).
    pub fn input_mut(&mut self, i: usize) -> Result<&mut [f32], Error> {
        let name = &self.name;
        let t = self.inputs.get_mut(i).ok_or_else(|| Error::Contract(format!("{name}: no input #{i}")))?;
        Ok(t.extract_tensor_mut().1)
    }

    /// Number of elements of output `i`.
    pub fn output_len(&self, i: usize) -> usize {
        self.output_lens.get(i).copied().unwrap_or(0)
    }

    /// Runs the graph and copies each output into the caller's buffers (`outs[i]` must have the
    /// output's element count).
    pub fn run(&mut self, outs: &mut [&mut [f32]]) -> Result<(), Error> {
        if outs.len() != self.output_names.len() {
            return Err(Error::Contract(format!(
                "{}: {} output buffers given, graph has {}",
                self.name,
                outs.len(),
                self.output_names.len()
            )));
        }
        let mut values: heapless::Vec<SessionInputValue<'_>, 6> = heapless::Vec::new();
        for t in &self.inputs {
            // Capacity is checked in `new` (<= 6 inputs).
            let _ = values.push(SessionInputValue::from(t));
        }
        let result = self
            .session
            .run_with_options(values.as_slice(), &self.options)
            .map_err(|e| Error::ort(format!("running {}", self.name), e))?;
        for (i, out) in outs.iter_mut().enumerate() {
            let v = &result[i];
            let (_, data) = v
                .try_extract_tensor::<f32>()
                .map_err(|e| Error::ort(format!("{}: reading output `{}`", self.name, self.output_names[i]), e))?;
            if data.len() != out.len() {
                return Err(Error::Contract(format!(
                    "{}: output `{}` has {} values, buffer {}",
                    self.name,
                    self.output_names[i],
                    data.len(),
                    out.len()
                )));
            }
            out.copy_from_slice(data);
        }
        Ok(())
    }

    /// Input names in order.
    pub fn input_names(&self) -> &[String] {
        &self.input_names
    }
    /// Output names in order.
    pub fn output_names(&self) -> &[String] {
        &self.output_names
    }
    /// Declared input/output metadata of the ONNX session itself, inputs first, in graph order.
    pub fn session_signature(&self) -> (Vec<DeclaredTensor>, Vec<DeclaredTensor>) {
        fn sig(dtype: &ort::value::ValueType) -> (Vec<i64>, bool) {
            let shape = dtype.tensor_shape().map(|s| s.iter().copied().collect()).unwrap_or_default();
            let is_f32 = matches!(dtype.tensor_type(), Some(ort::value::TensorElementType::Float32));
            (shape, is_f32)
        }
        let ins = self.session.inputs().iter().map(|o| {
            let (s, f) = sig(o.dtype());
            (o.name().to_string(), s, f)
        });
        let outs = self.session.outputs().iter().map(|o| {
            let (s, f) = sig(o.dtype());
            (o.name().to_string(), s, f)
        });
        (ins.collect(), outs.collect())
    }
}
