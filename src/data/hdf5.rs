//! HDF5 demonstration files in the robomimic / RoboCasa layout.
//!
//! ```text
//! data.attrs: env_args (JSON string), total (steps over all demos)
//! data/demo_<i>/actions                 [T, 7]        f32
//! data/demo_<i>/action_chunks           [T, C, 7]     f32   optional: each step's training chunk
//!                                                           (DAgger demos: the expert's plan)
//! data/demo_<i>/obs/<camera>_image      [T, H, W, 3]  u8
//! data/demo_<i>/obs/<camera>_depth      [T, H, W, 1]  f32   metres
//! data/demo_<i>/obs/point_cloud         [T, N, 6]     f32   xyz (robot base frame) + rgb in [0, 1]
//! data/demo_<i>/obs/robot0_eef_pos      [T, 3]        f32
//! data/demo_<i>/obs/robot0_eef_quat     [T, 4]        f32
//! data/demo_<i>/obs/robot0_gripper_qpos [T, 2]        f32
//! data/demo_<i>/obs/robot0_joint_pos    [T, J]        f32
//! data/demo_<i>/states                  [T, S]        f64   MuJoCo state (mj_getState, full physics)
//! data/demo_<i>/rewards                 [T]           f64
//! data/demo_<i>/dones                   [T]           i64
//! data/demo_<i>.attrs: num_samples (i64), model_file (MJCF), lang (instruction)
//! data/demo_<i>/next_obs/<key>          like obs/<key>, shifted one step (virtual, see below)
//! mask/train, mask/valid                [n]           fixed-length ASCII demo names
//! ```
//!
//! `next_obs` is what robomimic's `SequenceDataset` reads by default (`load_next_obs=True`):
//! step t holds obs t + 1, the last step repeats obs T - 1 (robomimic's own conversion scripts do
//! the same). Each `next_obs/<key>` is an HDF5 virtual dataset mapping onto `obs/<key>` of the
//! same file, so it costs a few hundred bytes instead of a second copy of every image. `mask/`
//! holds robomimic's filter keys: a deterministic split by demo index ([`valid_demos`]).
//! `env_args` carries robomimic's `env_name`, `type` and `env_kwargs` as well as our fields.
//!
//! Strings are variable-length UTF-8 (`VarLenUnicode`) so that h5py returns `str`. Rewards and
//! dones use robomimic's dtypes (float64, int64); the reader converts whatever numeric type it
//! finds. The writer never leaves a half-written file under the final name: it writes
//! `<out>.partial`, flushes after each demo and renames on [`DemoWriter::finish`].

use std::path::{Path, PathBuf};
use std::str::FromStr;

use hdf5::types::{FixedAscii, IntSize, TypeDescriptor, VarLenAscii, VarLenUnicode};
use hdf5::{Dataset, File, Group, H5Type, Location};
use ndarray::{ArrayViewD, IxDyn};

use super::{DataError, EnvArgs, Episode, KeyMap, QuatOrder, Result, ACTION_DIM, POINT_DIM};

/// gzip level of every dataset: level 1 compresses a 128x128 step in ~half the time of level 4
/// for a file only ~3% larger (measured on collected PnP demos).
const GZIP_LEVEL: u8 = 1;

/// Fraction of demos `mask/valid` gets unless [`DemoWriter::set_valid_fraction`] says otherwise
/// (robomimic's `split_train_val_from_hdf5` default).
pub const DEFAULT_VALID_FRACTION: f64 = 0.1;

/// `env_args["type"]`: robomimic's `EnvType.ROBOSUITE_TYPE`. The files follow robosuite's layout
/// (MuJoCo states, `model_file`, `robot0_*` keys) and robomimic knows no other MuJoCo type; our
/// kitchen is not a robosuite environment, so robomimic rollouts of it cannot be created.
pub const ROBOMIMIC_ENV_TYPE: i64 = 1;

/// Longest demo name a mask stores (`demo_` + 27 digits).
type MaskName = FixedAscii<32>;

/// Which of `num_demos` demos go to `mask/valid`: demo i when `floor((i + 1) f) > floor(i f)`,
/// i.e. every (1/f)-th demo. Deterministic, spread over the collection, and a demo's side never
/// changes when more demos are appended (so a resumed collection keeps its split).
pub fn valid_demos(num_demos: usize, fraction: f64) -> Vec<bool> {
    // The epsilon keeps 10 x 0.1 at 1 despite binary rounding.
    let count = |n: usize| (n as f64 * fraction + 1e-9).floor() as i64;
    (0..num_demos).map(|i| count(i + 1) > count(i)).collect()
}

fn h5err(context: impl Into<String>) -> impl FnOnce(hdf5::Error) -> DataError {
    let context = context.into();
    move |e| DataError::Hdf5 { context, message: e.to_string() }
}

/// The temporary name `<out>.partial` a collection writes to before it is renamed to `out`.
pub fn partial_path(out: &Path) -> PathBuf {
    let mut s = out.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

fn write_str_attr(loc: &Location, name: &str, value: &str, ctx: &str) -> Result<()> {
    // VarLenUnicode rejects interior NULs; an MJCF or instruction never has one, so say so.
    let v = VarLenUnicode::from_str(value)
        .map_err(|e| DataError::Invalid(format!("{ctx}: attribute `{name}` is not storable: {e}")))?;
    let a = loc
        .new_attr::<VarLenUnicode>()
        .shape(())
        .create(name)
        .map_err(h5err(format!("{ctx}: create attribute `{name}`")))?;
    a.as_writer()
        .write_scalar(&v)
        .map_err(h5err(format!("{ctx}: write attribute `{name}`")))
}

fn write_i64_attr(loc: &Location, name: &str, value: i64, ctx: &str) -> Result<()> {
    let a = loc
        .new_attr::<i64>()
        .shape(())
        .create(name)
        .map_err(h5err(format!("{ctx}: create attribute `{name}`")))?;
    a.as_writer()
        .write_scalar(&value)
        .map_err(h5err(format!("{ctx}: write attribute `{name}`")))
}

/// Reads a string attribute written by us (VarLenUnicode) or by h5py/older tools (VarLenAscii).
fn read_str_attr(loc: &Location, name: &str, file: &str, key_prefix: &str) -> Result<String> {
    if !loc.attr_names().map(|n| n.iter().any(|x| x == name)).unwrap_or(false) {
        return Err(DataError::Missing {
            file: file.into(),
            key: format!("{key_prefix}.attrs[\"{name}\"]"),
            why: "string attribute of the robomimic layout".into(),
        });
    }
    let a = loc.attr(name).map_err(h5err(format!("{file}: open attribute `{name}`")))?;
    if let Ok(v) = a.read_scalar::<VarLenUnicode>() {
        return Ok(v.as_str().to_string());
    }
    a.read_scalar::<VarLenAscii>()
        .map(|v| v.as_str().to_string())
        .map_err(h5err(format!(
            "{file}: attribute `{key_prefix}.attrs[\"{name}\"]` is not a variable-length string"
        )))
}

fn put<T: H5Type>(
    g: &Group,
    name: &str,
    data: &[T],
    shape: &[usize],
    chunk: &[usize],
    ctx: &str,
) -> Result<()> {
    let view = ArrayViewD::from_shape(IxDyn(shape), data).map_err(|e| {
        DataError::Invalid(format!("{ctx}/{name}: {} values do not fit shape {shape:?}: {e}", data.len()))
    })?;
    g.new_dataset_builder()
        .with_data(view)
        .chunk(chunk.to_vec())
        // Byte shuffling before gzip helps floats (depth, points) most, and costs little on u8.
        .shuffle()
        .deflate(GZIP_LEVEL)
        .create(name)
        .map_err(h5err(format!("{ctx}: write dataset `{name}` {shape:?}")))?;
    Ok(())
}

/// Creates `next_obs/<key>` for every dataset in `obs/` of the demo at `demo_path` (absolute,
/// e.g. `/data/demo_0`) as a virtual dataset of the same file: rows 0..T-1 map onto obs rows
/// 1..T, row T-1 onto obs row T-1 again.
fn write_next_obs(g: &Group, demo_path: &str, t: usize, ctx: &str) -> Result<()> {
    let obs = g.group("obs").map_err(h5err(format!("{ctx}: open obs")))?;
    let next = g.create_group("next_obs").map_err(h5err(format!("{ctx}: create group next_obs")))?;
    for key in obs.member_names().map_err(h5err(format!("{ctx}: list obs")))? {
        let src = obs.dataset(&key).map_err(h5err(format!("{ctx}: open obs/{key}")))?;
        let shape = src.shape();
        let dtype = src.dtype().map_err(h5err(format!("{ctx}: dtype of obs/{key}")))?;
        let rows = |r: std::ops::Range<usize>| -> hdf5::Hyperslab {
            let mut dims = vec![hdf5::SliceOrIndex::SliceCount { start: r.start, step: 1, count: r.len(), block: 1 }];
            dims.extend(shape[1..].iter().map(|&n| hdf5::SliceOrIndex::SliceCount { start: 0, step: 1, count: n, block: 1 }));
            dims.into()
        };
        let src_path = format!("{demo_path}/obs/{key}");
        let mut b = next.new_dataset_builder().empty_as(&dtype).shape(shape.clone());
        if t > 1 {
            b = b.virtual_map(".", &src_path, shape.clone(), rows(1..t), shape.clone(), rows(0..t - 1));
        }
        b = b.virtual_map(".", &src_path, shape.clone(), rows(t - 1..t), shape.clone(), rows(t - 1..t));
        b.create(key.as_str()).map_err(h5err(format!("{ctx}: create virtual dataset next_obs/{key}")))?;
    }
    Ok(())
}

/// Writes `names` as a fixed-length ASCII dataset `mask/<key>` (what robomimic's
/// `create_hdf5_filter_key` writes with `np.array(names, dtype="S")`).
fn write_mask(mask: &Group, key: &str, names: &[String], ctx: &str) -> Result<()> {
    let v: Vec<MaskName> = names
        .iter()
        .map(|n| MaskName::from_ascii(n.as_bytes()).map_err(|e| DataError::Invalid(format!("{ctx}: demo name `{n}` does not fit a mask: {e}"))))
        .collect::<Result<_>>()?;
    mask.new_dataset_builder()
        .with_data(&v[..])
        .create(key)
        .map_err(h5err(format!("{ctx}: write mask/{key}")))?;
    Ok(())
}

/// Writes demonstrations one at a time into `<out>.partial`, renamed to `out` by [`finish`].
///
/// [`finish`]: DemoWriter::finish
pub struct DemoWriter {
    file: File,
    data: Group,
    out: PathBuf,
    partial: PathBuf,
    num_demos: usize,
    total: usize,
    env: EnvArgs,
    last_seed: Option<u64>,
    valid_fraction: f64,
}

impl DemoWriter {
    /// Starts a new file; refuses when a `.partial` of an interrupted run is there (resume it or
    /// delete it), so finished demos are never overwritten by accident.
    pub fn create(out: &Path, env: &EnvArgs) -> Result<Self> {
        let partial = partial_path(out);
        if partial.exists() {
            return Err(DataError::Invalid(format!(
                "{} exists (an interrupted collection): pass --resume to continue it, or delete it",
                partial.display()
            )));
        }
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| DataError::Io {
                context: format!("create directory {}", dir.display()),
                source,
            })?;
        }
        let ctx = partial.display().to_string();
        let file = File::create(&partial).map_err(h5err(format!("create {ctx}")))?;
        let data = file.create_group("data").map_err(h5err(format!("{ctx}: create group `data`")))?;
        write_str_attr(&data, "env_args", &serde_json::to_string(&env_args_json(env))?, &ctx)?;
        file.flush().map_err(h5err(format!("flush {ctx}")))?;
        Ok(DemoWriter { file, data, out: out.to_path_buf(), partial, num_demos: 0, total: 0, env: env.clone(), last_seed: None, valid_fraction: DEFAULT_VALID_FRACTION })
    }

    /// Continues `<out>.partial` from an interrupted run: keeps its finished demos, drops a demo
    /// whose `num_samples` (written last) is missing, and checks the set-up matches `env` (except
    /// the seed, which the caller advances).
    pub fn resume(out: &Path, env: &EnvArgs) -> Result<Self> {
        let partial = partial_path(out);
        let ctx = partial.display().to_string();
        if !partial.exists() {
            return Err(DataError::Invalid(format!("--resume: {ctx} does not exist")));
        }
        let file = File::open_rw(&partial).map_err(h5err(format!("open {ctx}")))?;
        let data = file.group("data").map_err(|_| DataError::Missing {
            file: ctx.clone(),
            key: "data".into(),
            why: "the group that holds the demos".into(),
        })?;
        let stored: EnvArgs = serde_json::from_str(&read_str_attr(&data, "env_args", &ctx, "data")?)?;
        let comparable = |e: &EnvArgs| EnvArgs { seed: 0, ..e.clone() };
        if comparable(&stored) != comparable(env) {
            return Err(DataError::Invalid(format!(
                "--resume: {ctx} was collected with {stored:?}, not {env:?}"
            )));
        }
        let mut names = demo_names(&data, &ctx)?;
        // Only the last demo can be incomplete (each demo is flushed before the next starts).
        if let Some(last) = names.last().cloned() {
            let g = data.group(&last).map_err(h5err(format!("{ctx}: open {last}")))?;
            let done = g.attr_names().map(|n| n.iter().any(|x| x == "num_samples")).unwrap_or(false);
            if !done {
                data.unlink(&last).map_err(h5err(format!("{ctx}: drop incomplete {last}")))?;
                names.pop();
            }
        }
        let mut total = 0usize;
        let mut last_seed = None;
        for n in &names {
            let g = data.group(n).map_err(h5err(format!("{ctx}: open {n}")))?;
            if let Some(s) = g.attr("seed").ok().and_then(|a| a.read_scalar::<i64>().ok()) {
                last_seed = last_seed.max(Some(s as u64));
            }
            let a = g.attr("num_samples").map_err(h5err(format!("{ctx}: {n}.attrs[num_samples]")))?;
            total += a.read_scalar::<i64>().map_err(h5err(format!("{ctx}: {n}.attrs[num_samples]")))? as usize;
        }
        for (i, n) in names.iter().enumerate() {
            if *n != format!("demo_{i}") {
                return Err(DataError::Invalid(format!(
                    "--resume: {ctx} has demos that are not numbered 0..{}: found `{n}` at position {i}",
                    names.len()
                )));
            }
        }
        Ok(DemoWriter { file, data, out: out.to_path_buf(), partial, num_demos: names.len(), total, env: stored, last_seed, valid_fraction: DEFAULT_VALID_FRACTION })
    }

    /// Demos written so far (including those found by [`DemoWriter::resume`]).
    pub fn num_demos(&self) -> usize {
        self.num_demos
    }

    /// The largest per-demo `seed` found by [`DemoWriter::resume`] (a resumed run continues after it).
    pub fn last_seed(&self) -> Option<u64> {
        self.last_seed
    }

    /// Sets the fraction of demos [`finish`](DemoWriter::finish) lists in `mask/valid` (the rest
    /// go to `mask/train`); see [`valid_demos`]. Must be in [0, 1).
    pub fn set_valid_fraction(&mut self, fraction: f64) -> Result<()> {
        if !(0.0..1.0).contains(&fraction) {
            return Err(DataError::Invalid(format!("the validation fraction must be in [0, 1), found {fraction}")));
        }
        self.valid_fraction = fraction;
        Ok(())
    }

    /// The set-up this file is being collected with.
    pub fn env_args(&self) -> &EnvArgs {
        &self.env
    }

    /// Appends `ep` as `data/demo_<i>` and flushes, so it survives a crash; returns `i`.
    pub fn write_demo(&mut self, ep: &Episode) -> Result<usize> {
        ep.validate()?;
        if ep.cameras != self.env.camera_names || ep.height != self.env.image_height || ep.width != self.env.image_width {
            return Err(DataError::Invalid(format!(
                "episode cameras {:?} at {}x{} do not match the file's {:?} at {}x{}",
                ep.cameras, ep.height, ep.width, self.env.camera_names, self.env.image_height, self.env.image_width
            )));
        }
        let i = self.num_demos;
        let name = format!("demo_{i}");
        let ctx = format!("{}: data/{name}", self.partial.display());
        let g = self.data.create_group(&name).map_err(h5err(format!("{ctx}: create group")))?;
        let obs = g.create_group("obs").map_err(h5err(format!("{ctx}: create group obs")))?;
        let t = ep.len();
        let (h, w) = (ep.height, ep.width);
        // Per-step chunks for the big arrays: readers fetch single steps; whole-T chunks for the rest.
        put(&g, "actions", &ep.actions, &[t, ACTION_DIM], &[t, ACTION_DIM], &ctx)?;
        if ep.chunk_len > 0 {
            let c = ep.chunk_len;
            put(&g, "action_chunks", &ep.action_chunks, &[t, c, ACTION_DIM], &[t, c, ACTION_DIM], &ctx)?;
        }
        for (c, cam) in ep.cameras.iter().enumerate() {
            put(&obs, &format!("{cam}_image"), &ep.images[c], &[t, h, w, 3], &[1, h, w, 3], &ctx)?;
            if !ep.depths[c].is_empty() {
                put(&obs, &format!("{cam}_depth"), &ep.depths[c], &[t, h, w, 1], &[1, h, w, 1], &ctx)?;
            }
        }
        if ep.num_points > 0 {
            put(&obs, "point_cloud", &ep.point_cloud, &[t, ep.num_points, POINT_DIM], &[1, ep.num_points, POINT_DIM], &ctx)?;
        }
        put(&obs, "robot0_eef_pos", &ep.eef_pos, &[t, 3], &[t, 3], &ctx)?;
        put(&obs, "robot0_eef_quat", &ep.eef_quat, &[t, 4], &[t, 4], &ctx)?;
        put(&obs, "robot0_gripper_qpos", &ep.gripper_qpos, &[t, 2], &[t, 2], &ctx)?;
        put(&obs, "robot0_joint_pos", &ep.joint_pos, &[t, ep.joint_dim], &[t, ep.joint_dim.max(1)], &ctx)?;
        put(&g, "states", &ep.states, &[t, ep.state_dim], &[t, ep.state_dim.max(1)], &ctx)?;
        let rewards: Vec<f64> = ep.rewards.iter().map(|&r| r as f64).collect();
        let dones: Vec<i64> = ep.dones.iter().map(|&d| d as i64).collect();
        put(&g, "rewards", &rewards, &[t], &[t], &ctx)?;
        put(&g, "dones", &dones, &[t], &[t], &ctx)?;
        write_next_obs(&g, &format!("/data/{name}"), t, &ctx)?;
        write_str_attr(&g, "model_file", &ep.model_file, &ctx)?;
        write_str_attr(&g, "lang", &ep.lang, &ctx)?;
        if let Some(seed) = ep.seed {
            write_i64_attr(&g, "seed", seed as i64, &ctx)?;
        }
        // Written last: its presence marks the demo complete for `resume`.
        write_i64_attr(&g, "num_samples", t as i64, &ctx)?;
        self.file.flush().map_err(h5err(format!("{ctx}: flush")))?;
        self.num_demos += 1;
        self.total += t;
        Ok(i)
    }

    /// Writes `data.attrs["total"]` and the `mask/train` / `mask/valid` split, closes the file
    /// and renames `<out>.partial` to `out`.
    pub fn finish(self) -> Result<PathBuf> {
        let ctx = self.partial.display().to_string();
        if self.data.attr_names().map(|n| n.iter().any(|x| x == "total")).unwrap_or(false) {
            self.data.delete_attr("total").map_err(h5err(format!("{ctx}: replace data.attrs[total]")))?;
        }
        write_i64_attr(&self.data, "total", self.total as i64, &ctx)?;
        if self.file.link_exists("mask") {
            self.file.unlink("mask").map_err(h5err(format!("{ctx}: replace mask/")))?;
        }
        let mask = self.file.create_group("mask").map_err(h5err(format!("{ctx}: create group mask")))?;
        let (mut train, mut valid) = (Vec::new(), Vec::new());
        for (i, v) in valid_demos(self.num_demos, self.valid_fraction).into_iter().enumerate() {
            if v { &mut valid } else { &mut train }.push(format!("demo_{i}"));
        }
        write_mask(&mask, "train", &train, &ctx)?;
        write_mask(&mask, "valid", &valid, &ctx)?;
        drop(mask);
        let DemoWriter { file, data, out, partial, .. } = self;
        drop(data);
        file.close().map_err(h5err(format!("close {ctx}")))?;
        // Synced before the rename, so the finished name never points at unflushed data.
        crate::fsio::persist(&partial, &out).map_err(|source| DataError::Io { context: "finishing the demo file".into(), source })?;
        Ok(out)
    }
}

/// `env_args` as stored: our fields, plus robomimic's `env_name`, `type` and `env_kwargs` (what
/// `FileUtils.get_env_metadata_from_dataset` returns and `EnvUtils` reads).
fn env_args_json(env: &EnvArgs) -> serde_json::Value {
    let mut v = serde_json::to_value(env).unwrap_or_default();
    if let Some(m) = v.as_object_mut() {
        m.insert("env_name".into(), env.task.clone().into());
        m.insert("type".into(), ROBOMIMIC_ENV_TYPE.into());
        m.insert(
            "env_kwargs".into(),
            serde_json::json!({
                "camera_names": env.camera_names,
                "camera_heights": env.image_height,
                "camera_widths": env.image_width,
                "control_freq": env.control_freq,
            }),
        );
    }
    v
}

/// `demo_<i>` names under `data`, sorted by `i` (not by string, so demo_10 follows demo_9).
fn demo_names(data: &Group, file: &str) -> Result<Vec<String>> {
    let mut names: Vec<(u64, String)> = data
        .member_names()
        .map_err(h5err(format!("{file}: list data/")))?
        .into_iter()
        .filter_map(|n| n.strip_prefix("demo_").and_then(|i| i.parse().ok()).map(|i| (i, n.clone())))
        .collect();
    names.sort();
    Ok(names.into_iter().map(|(_, n)| n).collect())
}

/// What `fpv replay` needs of a demo, without reading its images.
#[derive(Debug, Clone)]
pub struct ReplayData {
    /// `[T, S]` MuJoCo states.
    pub states: Vec<f64>,
    /// `S`.
    pub state_dim: usize,
    /// The scene MJCF.
    pub model_file: String,
    /// The instruction.
    pub lang: String,
}

/// An open demonstration file (ours, or robomimic's / RoboCasa's with the same keys).
pub struct DemoFile {
    file: File,
    path: String,
    demos: Vec<String>,
    /// The crop its `env_args` record (the default for files whose `env_args` are not ours).
    crop: super::PointCrop,
    /// Whether its `env_args` say the images were masked to the crop.
    mask_images: bool,
    /// How many points per cloud its `env_args` say were sampled near the hand.
    hand_points: usize,
    /// The expert its `env_args` record (`None` when they do not say).
    expert: Option<super::ExpertRecord>,
}

impl DemoFile {
    /// Opens `path` read-only and lists its demos; fails when `data` is missing.
    pub fn open(path: &Path) -> Result<Self> {
        let p = path.display().to_string();
        if !path.exists() {
            return Err(DataError::Invalid(format!("{p}: no such file")));
        }
        let file = File::open(path).map_err(h5err(format!("open {p} as HDF5")))?;
        let data = file.group("data").map_err(|_| DataError::Missing {
            file: p.clone(),
            key: "data".into(),
            why: "the group that holds the demos".into(),
        })?;
        let demos = demo_names(&data, &p)?;
        let mut f = DemoFile { file, path: p, demos, crop: Default::default(), mask_images: false, hand_points: 0, expert: None };
        // Our files say how their clouds were cropped and which expert drove; others (robomimic)
        // keep the defaults.
        if let Ok(env) = f.env_args() {
            f.crop = env.crop;
            f.mask_images = env.mask_images;
            f.hand_points = env.hand_points;
            f.expert = env.expert;
        }
        Ok(f)
    }

    /// Number of demos.
    pub fn len(&self) -> usize {
        self.demos.len()
    }

    /// Whether the file has no demo.
    pub fn is_empty(&self) -> bool {
        self.demos.is_empty()
    }

    /// Demo group names, in index order.
    pub fn demo_names(&self) -> &[String] {
        &self.demos
    }

    fn data(&self) -> Result<Group> {
        self.file.group("data").map_err(h5err(format!("{}: open data", self.path)))
    }

    /// The raw `data.attrs["env_args"]` JSON string.
    pub fn env_args_json(&self) -> Result<String> {
        let data = self.data()?;
        read_str_attr(&data, "env_args", &self.path, "data")
    }

    /// `env_args` parsed as ours (fails on robomimic files, whose JSON has other fields).
    pub fn env_args(&self) -> Result<EnvArgs> {
        Ok(serde_json::from_str(&self.env_args_json()?)?)
    }

    /// `data.attrs["total"]` when present (robomimic writes it; we write it on finish).
    pub fn total(&self) -> Option<usize> {
        let a = self.data().ok()?.attr("total").ok()?;
        a.read_scalar::<i64>().ok().map(|v| v as usize)
    }

    fn demo_group(&self, index: usize) -> Result<(Group, String)> {
        let name = self.demos.get(index).ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: demo index {index} out of range: the file has {} demos (0..{})",
                self.path,
                self.demos.len(),
                self.demos.len()
            ))
        })?;
        let g = self.data()?.group(name).map_err(h5err(format!("{}: open data/{name}", self.path)))?;
        Ok((g, format!("data/{name}")))
    }

    /// Camera names: from `env_args` (`camera_names`, or robomimic's `env_kwargs.camera_names`)
    /// when they all have `<camera>_image` in the demo, else every `<name>_image` key, sorted.
    fn cameras(&self, obs: &Group) -> Result<Vec<String>> {
        let keys = obs.member_names().map_err(h5err(format!("{}: list obs", self.path)))?;
        let has = |c: &String| keys.iter().any(|k| *k == format!("{c}_image"));
        if let Ok(json) = self.env_args_json() {
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&json) {
                let list = v.get("camera_names").or_else(|| v.get("env_kwargs").and_then(|k| k.get("camera_names")));
                if let Some(list) = list.and_then(|l| l.as_array()) {
                    let cams: Vec<String> = list.iter().filter_map(|c| c.as_str().map(String::from)).collect();
                    if !cams.is_empty() && cams.iter().all(has) {
                        return Ok(cams);
                    }
                }
            }
        }
        let mut cams: Vec<String> = keys.iter().filter_map(|k| k.strip_suffix("_image").map(String::from)).collect();
        cams.sort();
        Ok(cams)
    }

    /// Reads demo `index` whole with our key names; the cameras are `env_args`' camera names
    /// when each has `<camera>_image`, else every `<name>_image` key, sorted. Depth and point cloud are optional (RoboCasa files lack them): absent ones come
    /// back empty; everything else of the layout is required.
    pub fn read_demo(&self, index: usize) -> Result<Episode> {
        self.read_demo_with(index, &KeyMap { images: Vec::new(), ..KeyMap::default() })
    }

    /// Reads demo `index` whole, finding each array where `keys` says (`keys.images` empty: the
    /// cameras found as in [`DemoFile::read_demo`]). The camera names of the episode are the
    /// image keys without their `_image` suffix; the quaternion comes back w-x-y-z.
    pub fn read_demo_with(&self, index: usize, keys: &KeyMap) -> Result<Episode> {
        let (g, gk) = self.demo_group(index)?;
        let obs_key = format!("{gk}/obs");
        let obs = g.group("obs").map_err(|_| self.missing(&obs_key, "observation group"))?;
        let image_keys: Vec<String> = if keys.images.is_empty() {
            self.cameras(&obs)?.into_iter().map(|c| format!("{c}_image")).collect()
        } else {
            keys.images.clone()
        };
        if image_keys.is_empty() {
            return Err(self.missing(&format!("{obs_key}/<camera>_image"), "at least one camera image"));
        }
        let cameras: Vec<String> = image_keys.iter().map(|k| k.strip_suffix("_image").unwrap_or(k).to_string()).collect();
        let (actions, t) = self.read_actions(&g, &gk, &keys.actions)?;
        // Observations and actions must have one row per step: say so, rather than report the
        // first observation read against the actions' T as a shape error of that observation.
        let first_image = &image_keys[0];
        if let Some(n) = obs.dataset(first_image).ok().and_then(|d| d.shape().first().copied()).filter(|&n| n != t) {
            return Err(DataError::Invalid(format!(
                "{}: {gk}/actions has {t} steps but {obs_key}/{first_image} has {n}; expected one action per observation",
                self.path
            )));
        }
        let mut ep = Episode::new(&cameras, 0, 0);
        for (c, key) in image_keys.iter().enumerate() {
            self.expect_u8(&obs, &obs_key, key)?;
            let (img, s) = self.read::<u8>(&obs, &obs_key, key, &[Some(t), None, None, Some(3)], "[T, H, W, 3]")?;
            if c == 0 {
                ep.height = s[1];
                ep.width = s[2];
            } else if (s[1], s[2]) != (ep.height, ep.width) {
                return Err(self.shape(&obs_key, key, &format!("[{t}, {}, {}, 3] like the first camera", ep.height, ep.width), s));
            }
            ep.images[c] = img;
            let dkey = format!("{}_depth", cameras[c]);
            if obs.link_exists(&dkey) {
                let (d, _) = self.read::<f32>(&obs, &obs_key, &dkey, &[Some(t), Some(ep.height), Some(ep.width), Some(1)], &format!("[{t}, {}, {}, 1]", ep.height, ep.width))?;
                ep.depths[c] = d;
            }
        }
        if !keys.point_cloud.is_empty() && obs.link_exists(&keys.point_cloud) {
            let (pc, s) = self.read::<f32>(&obs, &obs_key, &keys.point_cloud, &[Some(t), None, Some(POINT_DIM)], "[T, N, 6]")?;
            ep.num_points = s[1];
            ep.point_cloud = pc;
            ep.crop = self.crop;
        }
        ep.mask_images = self.mask_images;
        ep.hand_points = self.hand_points;
        ep.expert = self.expert;
        ep.eef_pos = self.read::<f32>(&obs, &obs_key, &keys.eef_pos, &[Some(t), Some(3)], "[T, 3]")?.0;
        ep.eef_quat = self.read::<f32>(&obs, &obs_key, &keys.eef_quat, &[Some(t), Some(4)], "[T, 4]")?.0;
        if keys.eef_quat_order == QuatOrder::Xyzw {
            for q in ep.eef_quat.chunks_exact_mut(4) {
                q.rotate_right(1);
            }
        }
        ep.gripper_qpos = self.read::<f32>(&obs, &obs_key, &keys.gripper_qpos, &[Some(t), Some(2)], "[T, 2]")?.0;
        let (jp, s) = self.read::<f32>(&obs, &obs_key, &keys.joint_pos, &[Some(t), None], "[T, J]")?;
        ep.joint_dim = s[1];
        ep.joint_pos = jp;
        let (states, s) = self.read::<f64>(&g, &gk, "states", &[Some(t), None], "[T, S]")?;
        ep.state_dim = s[1];
        ep.states = states;
        ep.rewards = self.read::<f32>(&g, &gk, "rewards", &[Some(t)], "[T]")?.0;
        ep.dones = self.read::<i64>(&g, &gk, "dones", &[Some(t)], "[T]")?.0.into_iter().map(|d| d != 0).collect();
        ep.actions = actions;
        if g.link_exists("action_chunks") {
            let (chunks, s) = self.read::<f32>(&g, &gk, "action_chunks", &[Some(t), None, Some(ACTION_DIM)], "[T, C, 7]")?;
            ep.chunk_len = s[1];
            ep.action_chunks = chunks;
        }
        ep.model_file = read_str_attr(&g, "model_file", &self.path, &gk)?;
        ep.lang = self.instruction(&g, &gk);
        ep.seed = g.attr("seed").ok().and_then(|a| a.read_scalar::<i64>().ok()).map(|s| s as u64);
        self.check_num_samples(&g, &gk, t)?;
        ep.validate()?;
        Ok(ep)
    }

    /// The instruction: our `lang` attribute, else RoboCasa's `ep_meta` JSON `lang`, else empty
    /// (robomimic files have none).
    fn instruction(&self, g: &Group, gk: &str) -> String {
        if let Ok(lang) = read_str_attr(g, "lang", &self.path, gk) {
            return lang;
        }
        read_str_attr(g, "ep_meta", &self.path, gk)
            .ok()
            .and_then(|m| serde_json::from_str::<serde_json::Value>(&m).ok())
            .and_then(|m| m.get("lang").and_then(|l| l.as_str()).map(String::from))
            .unwrap_or_default()
    }

    /// Reads the action datasets `keys` (`[T, k]` or `[T]` each) and joins them column-wise
    /// into `[T, 7]`; returns the rows and T.
    fn read_actions(&self, g: &Group, gk: &str, keys: &[String]) -> Result<(Vec<f32>, usize)> {
        if keys.is_empty() {
            return Err(DataError::Invalid(format!("{}: data.keys.actions names no dataset; expected e.g. [\"actions\"]", self.path)));
        }
        let mut parts: Vec<(Vec<f32>, Vec<usize>)> = Vec::new();
        for key in keys {
            let t = parts.first().map(|p| p.1[0]);
            let dims = if self.dataset(g, gk, key)?.shape().len() == 1 { vec![t] } else { vec![t, None] };
            parts.push(self.read::<f32>(g, gk, key, &dims, "[T, k] (or [T]) with the T of the first action key")?);
        }
        let t = parts[0].1[0];
        let widths: Vec<usize> = parts.iter().map(|(_, s)| s.get(1).copied().unwrap_or(1)).collect();
        let total: usize = widths.iter().sum();
        if total != ACTION_DIM {
            let found: Vec<String> = keys.iter().zip(&widths).map(|(k, w)| format!("{gk}/{k} ({w})")).collect();
            return Err(DataError::Invalid(format!(
                "{}: the action keys give {total} columns, expected {ACTION_DIM} (delta position 3, delta axis-angle 3, gripper 1): {}",
                self.path,
                found.join(" + ")
            )));
        }
        let mut out = Vec::with_capacity(t * ACTION_DIM);
        for r in 0..t {
            for ((v, _), &w) in parts.iter().zip(&widths) {
                out.extend_from_slice(&v[r * w..(r + 1) * w]);
            }
        }
        Ok((out, t))
    }

    /// The demo indices listed in `mask/<key>` (robomimic's filter keys, e.g. `train`), in file
    /// order; `None` when the file has no such mask (files written before masks existed).
    pub fn mask(&self, key: &str) -> Result<Option<Vec<usize>>> {
        let path = format!("mask/{key}");
        if !self.file.link_exists("mask") || !self.file.group("mask").map(|m| m.link_exists(key)).unwrap_or(false) {
            return Ok(None);
        }
        let ds = self.file.dataset(&path).map_err(h5err(format!("{}: open {path}", self.path)))?;
        // robomimic writes fixed-length byte strings; other tools write variable-length ones.
        let names: Vec<String> = if let Ok(v) = ds.read_raw::<MaskName>() {
            v.iter().map(|n| n.as_str().to_string()).collect()
        } else if let Ok(v) = ds.read_raw::<VarLenUnicode>() {
            v.iter().map(|n| n.as_str().to_string()).collect()
        } else {
            ds.read_raw::<VarLenAscii>()
                .map_err(h5err(format!("{}: {path} is not a list of demo names (strings)", self.path)))?
                .iter()
                .map(|n| n.as_str().to_string())
                .collect()
        };
        let mut idx: Vec<usize> = names
            .iter()
            .map(|n| {
                self.demos.iter().position(|d| d == n).ok_or_else(|| {
                    DataError::Invalid(format!("{}: {path} lists `{n}`, which is not a demo of data/ ({} demos)", self.path, self.demos.len()))
                })
            })
            .collect::<Result<_>>()?;
        idx.sort_unstable();
        idx.dedup();
        Ok(Some(idx))
    }

    /// Reads only what a replay needs: states, MJCF and instruction.
    pub fn read_replay(&self, index: usize) -> Result<ReplayData> {
        let (g, gk) = self.demo_group(index)?;
        let (states, s) = self.read::<f64>(&g, &gk, "states", &[None, None], "[T, S]")?;
        let model_file = read_str_attr(&g, "model_file", &self.path, &gk)?;
        let lang = self.instruction(&g, &gk);
        Ok(ReplayData { states, state_dim: s[1], model_file, lang })
    }

    fn missing(&self, key: &str, why: &str) -> DataError {
        DataError::Missing { file: self.path.clone(), key: key.into(), why: why.into() }
    }

    fn shape(&self, prefix: &str, key: &str, expected: &str, found: Vec<usize>) -> DataError {
        DataError::Shape { file: self.path.clone(), key: format!("{prefix}/{key}"), expected: expected.into(), found }
    }

    fn check_num_samples(&self, g: &Group, gk: &str, t: usize) -> Result<()> {
        let a = g.attr("num_samples").map_err(|_| self.missing(&format!("{gk}.attrs[\"num_samples\"]"), "step count of the demo"))?;
        let n = a.read_scalar::<i64>().map_err(h5err(format!("{}: {gk}.attrs[num_samples]", self.path)))?;
        if n as usize != t {
            return Err(DataError::Invalid(format!("{}: {gk}.attrs[\"num_samples\"] is {n} but actions has {t} rows", self.path)));
        }
        Ok(())
    }

    fn expect_u8(&self, g: &Group, prefix: &str, key: &str) -> Result<()> {
        let ds = self.dataset(g, prefix, key)?;
        let d = ds.dtype().and_then(|t| t.to_descriptor()).map_err(h5err(format!("{}: {prefix}/{key} dtype", self.path)))?;
        if d != TypeDescriptor::Unsigned(IntSize::U1) {
            return Err(DataError::Invalid(format!("{}: {prefix}/{key} has dtype {d}, expected uint8", self.path)));
        }
        Ok(())
    }

    fn dataset(&self, g: &Group, prefix: &str, key: &str) -> Result<Dataset> {
        if !g.link_exists(key) {
            return Err(self.missing(&format!("{prefix}/{key}"), "dataset of the robomimic layout"));
        }
        g.dataset(key).map_err(h5err(format!("{}: open {prefix}/{key}", self.path)))
    }

    /// Reads a dataset, checking its rank and the dims given as `Some`; returns data and shape.
    fn read<T: H5Type>(
        &self,
        g: &Group,
        prefix: &str,
        key: &str,
        dims: &[Option<usize>],
        expected: &str,
    ) -> Result<(Vec<T>, Vec<usize>)> {
        let ds = self.dataset(g, prefix, key)?;
        let shape = ds.shape();
        let ok = shape.len() == dims.len() && shape.iter().zip(dims).all(|(s, d)| d.is_none_or(|d| d == *s));
        if !ok {
            return Err(self.shape(prefix, key, expected, shape));
        }
        let v = ds.read_raw::<T>().map_err(h5err(format!(
            "{}: read {prefix}/{key} as {}",
            self.path,
            std::any::type_name::<T>()
        )))?;
        Ok((v, shape))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Frame, Proprio, Step, CAMERA_NAMES};

    fn env() -> EnvArgs {
        EnvArgs {
            task: "OpenDrawer".into(),
            split: "train".into(),
            seed: 3,
            camera_names: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
            image_height: 4,
            image_width: 5,
            num_points: 8,
            control_freq: 20.0,
            noise_seed: 0,
            part_shift: 0,
            detour: 0,
            miss_grasp: 0.0,
            crop: crate::data::PointCrop::Box([-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]),
            mask_images: true,
            hand_points: 3,
            expert: Some(crate::data::ExpertRecord { gain: 0.3, max_action: 0.4, funnel: true, push: false }),
        }
    }

    fn episode(t: usize, tag: u8) -> Episode {
        let e = env();
        let mut ep = Episode::new(&e.camera_names, 4, 5);
        // Read back, an episode carries its file's crop and image masking.
        ep.crop = e.crop;
        ep.mask_images = e.mask_images;
        ep.hand_points = e.hand_points;
        ep.expert = e.expert;
        for k in 0..t {
            let step = Step {
                frames: (0..3)
                    .map(|c| Frame { rgb: vec![tag + c as u8 + k as u8; 60], depth: vec![0.5 + k as f32; 20] })
                    .collect(),
                point_cloud: (0..48).map(|i| i as f32 * 0.01 + k as f32).collect(),
                proprio: Proprio { eef_pos: [1.0, 2.0, k as f32], eef_quat: [1.0, 0.0, 0.0, 0.0], gripper_qpos: [0.01, -0.01], joint_pos: vec![k as f32; 7] },
                action: [k as f32, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0],
                state: vec![k as f64 * 0.5; 11],
                reward: if k + 1 == t { 1.0 } else { 0.0 },
                done: k + 1 == t,
                // Tag 50's demo carries per-step training chunks (a DAgger demo), 10's does not.
                plan: if tag == 50 { (0..3).map(|j| [k as f32 + 0.1 * j as f32; 7]).collect() } else { Vec::new() },
            };
            ep.push(&step).unwrap();
        }
        ep.model_file = "<mujoco model=\"kitchen\"/>".into();
        ep.lang = "open the drawer — gently".into();
        ep.seed = Some(100 + tag as u64);
        ep
    }

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("fpvnet-hdf5-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("demos.hdf5")
    }

    #[test]
    fn round_trip_and_layout() {
        let out = tmp("rt");
        let mut w = DemoWriter::create(&out, &env()).unwrap();
        let a = episode(3, 10);
        let b = episode(2, 50);
        assert_eq!(w.write_demo(&a).unwrap(), 0);
        assert_eq!(w.write_demo(&b).unwrap(), 1);
        assert!(partial_path(&out).exists() && !out.exists());
        w.finish().unwrap();
        assert!(out.exists() && !partial_path(&out).exists());

        let f = DemoFile::open(&out).unwrap();
        assert_eq!(f.demo_names(), ["demo_0", "demo_1"]);
        assert_eq!(f.env_args().unwrap(), env());
        assert_eq!(f.total(), Some(5));
        let json: serde_json::Value = serde_json::from_str(&f.env_args_json().unwrap()).unwrap();
        assert_eq!(json["env_kwargs"]["control_freq"], 20.0);
        assert_eq!(f.read_demo(0).unwrap(), a);
        assert_eq!(f.read_demo(1).unwrap(), b);
        let r = f.read_replay(1).unwrap();
        assert_eq!((r.state_dim, r.states.len()), (11, 22));

        // Raw layout: shapes and dtypes as robomimic tools expect them.
        let h = File::open(&out).unwrap();
        let shape = |k: &str| h.dataset(k).unwrap().shape();
        assert_eq!(shape("data/demo_0/obs/eye_in_hand_image"), [3, 4, 5, 3]);
        assert_eq!(shape("data/demo_0/obs/left_agentview_depth"), [3, 4, 5, 1]);
        assert_eq!(shape("data/demo_0/obs/point_cloud"), [3, 8, 6]);
        assert_eq!(shape("data/demo_0/states"), [3, 11]);
        assert_eq!(shape("data/demo_1/action_chunks"), [2, 3, 7]);
        assert!(!h.link_exists("data/demo_0/action_chunks"), "a plain demo has no chunk labels");
        assert_eq!(f.read_demo(1).unwrap().chunk_len, 3);
        let dt = |k: &str| h.dataset(k).unwrap().dtype().unwrap().to_descriptor().unwrap();
        assert_eq!(dt("data/demo_0/actions"), TypeDescriptor::Float(hdf5::types::FloatSize::U4));
        assert_eq!(dt("data/demo_0/dones"), TypeDescriptor::Integer(IntSize::U8));
        let lang = h.group("data/demo_0").unwrap().attr("lang").unwrap();
        assert_eq!(lang.read_scalar::<VarLenUnicode>().unwrap().as_str(), "open the drawer — gently");
        assert!(h.dataset("data/demo_0/obs/point_cloud").unwrap().filters().iter().any(|f| matches!(f, hdf5::filters::Filter::Deflate(_))));

        let err = f.read_demo(2).unwrap_err().to_string();
        assert!(err.contains("out of range") && err.contains("2 demos"), "{err}");

        // What robomimic's loaders read by default: env_args["type"], next_obs, mask/.
        assert_eq!(json["type"], ROBOMIMIC_ENV_TYPE);
        assert_eq!(json["env_name"], "OpenDrawer");
        let obs_keys = h.group("data/demo_0/obs").unwrap().member_names().unwrap();
        assert_eq!(h.group("data/demo_0/next_obs").unwrap().member_names().unwrap(), obs_keys);
        for key in &obs_keys {
            let (o, n) = (h.dataset(&format!("data/demo_0/obs/{key}")).unwrap(), h.dataset(&format!("data/demo_0/next_obs/{key}")).unwrap());
            assert_eq!(o.shape(), n.shape(), "{key}");
            assert_eq!(o.dtype().unwrap().to_descriptor().unwrap(), n.dtype().unwrap().to_descriptor().unwrap(), "{key}");
        }
        // Shifted by one step, the last step repeated: obs rows 1, 2, 2.
        let rows = |k: &str| h.dataset(k).unwrap().read_raw::<f32>().unwrap();
        let (o, n) = (rows("data/demo_0/obs/robot0_eef_pos"), rows("data/demo_0/next_obs/robot0_eef_pos"));
        assert_eq!(n, [&o[3..6], &o[6..9], &o[6..9]].concat());
        let img = |k: &str| h.dataset(k).unwrap().read_raw::<u8>().unwrap();
        let (o, n) = (img("data/demo_1/obs/eye_in_hand_image"), img("data/demo_1/next_obs/eye_in_hand_image"));
        assert_eq!(n, [&o[60..], &o[60..]].concat(), "2-step demo: next_obs is obs row 1 twice");
        assert!(o[..60] != o[60..], "the fixture's rows differ, so the shift is visible");
        // Two demos at 10%: no validation demo, both train (robomimic's int(0.1 n) split agrees).
        assert_eq!(f.mask("train").unwrap(), Some(vec![0, 1]));
        assert_eq!(f.mask("valid").unwrap(), Some(vec![]));
        assert_eq!(f.mask("nope").unwrap(), None);
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    #[test]
    fn validation_split_is_every_tenth_demo_and_stable() {
        let idx = |n, f| valid_demos(n, f).iter().enumerate().filter(|(_, v)| **v).map(|(i, _)| i).collect::<Vec<_>>();
        assert_eq!(idx(25, 0.1), [9, 19]);
        assert_eq!(idx(100, 0.1).len(), 10);
        assert_eq!(idx(9, 0.1), Vec::<usize>::new());
        assert_eq!(idx(6, 0.5), [1, 3, 5]);
        assert_eq!(idx(5, 0.0), Vec::<usize>::new());
        // Appending demos never moves an existing demo to the other side.
        assert_eq!(valid_demos(30, 0.2)[..17], valid_demos(17, 0.2)[..]);
    }

    #[test]
    fn finish_writes_the_configured_split_and_rejects_bad_fractions() {
        let out = tmp("split");
        let mut w = DemoWriter::create(&out, &env()).unwrap();
        assert!(w.set_valid_fraction(1.0).unwrap_err().to_string().contains("[0, 1)"));
        assert!(w.set_valid_fraction(-0.1).is_err());
        w.set_valid_fraction(0.5).unwrap();
        for k in 0..4 {
            w.write_demo(&episode(1 + k, k as u8)).unwrap();
        }
        w.finish().unwrap();
        let f = DemoFile::open(&out).unwrap();
        assert_eq!(f.mask("train").unwrap(), Some(vec![0, 2]));
        assert_eq!(f.mask("valid").unwrap(), Some(vec![1, 3]));
        // A 1-step demo maps its only next_obs row onto its only obs row.
        let h = File::open(&out).unwrap();
        let a = h.dataset("data/demo_0/obs/point_cloud").unwrap().read_raw::<f32>().unwrap();
        assert_eq!(h.dataset("data/demo_0/next_obs/point_cloud").unwrap().read_raw::<f32>().unwrap(), a);
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    /// A file of this writer with `next_obs` and `mask/` deleted (what files written before they
    /// existed look like) still reads, and has no mask.
    #[test]
    fn reads_files_without_next_obs_and_mask() {
        let out = tmp("old");
        let mut w = DemoWriter::create(&out, &env()).unwrap();
        let a = episode(3, 7);
        w.write_demo(&a).unwrap();
        w.finish().unwrap();
        {
            let h = File::open_rw(&out).unwrap();
            h.group("data/demo_0").unwrap().unlink("next_obs").unwrap();
            h.unlink("mask").unwrap();
        }
        let h = File::open(&out).unwrap();
        assert!(!h.link_exists("mask") && !h.group("data/demo_0").unwrap().link_exists("next_obs"));
        drop(h);
        let f = DemoFile::open(&out).unwrap();
        assert_eq!(f.read_demo(0).unwrap(), a);
        assert_eq!(f.read_demo_with(0, &KeyMap::default()).unwrap(), a);
        assert_eq!(f.mask("train").unwrap(), None);
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    /// Masks as other tools write them: shorter fixed-length strings (h5py's `dtype="S"`) and
    /// variable-length ones; a name that is no demo is an error naming it.
    #[test]
    fn reads_masks_of_other_writers() {
        let out = tmp("masks");
        let mut w = DemoWriter::create(&out, &env()).unwrap();
        for k in 0..3 {
            w.write_demo(&episode(2, k)).unwrap();
        }
        w.finish().unwrap();
        {
            let h = File::open_rw(&out).unwrap();
            let m = h.group("mask").unwrap();
            let short: Vec<FixedAscii<6>> = ["demo_2", "demo_0"].iter().map(|s| FixedAscii::from_ascii(s.as_bytes()).unwrap()).collect();
            m.new_dataset_builder().with_data(&short[..]).create("short").unwrap();
            let vl: Vec<VarLenUnicode> = ["demo_1"].iter().map(|s| VarLenUnicode::from_str(s).unwrap()).collect();
            m.new_dataset_builder().with_data(&vl[..]).create("vlen").unwrap();
            let bad: Vec<MaskName> = vec![MaskName::from_ascii(b"demo_9").unwrap()];
            m.new_dataset_builder().with_data(&bad[..]).create("bad").unwrap();
        }
        let f = DemoFile::open(&out).unwrap();
        assert_eq!(f.mask("short").unwrap(), Some(vec![0, 2]));
        assert_eq!(f.mask("vlen").unwrap(), Some(vec![1]));
        let err = f.mask("bad").unwrap_err().to_string();
        assert!(err.contains("mask/bad") && err.contains("demo_9") && err.contains("3 demos"), "{err}");
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    /// A demo in RoboCasa's naming (its cameras, 12-wide `actions` with the arm's part in
    /// `action_dict/`, x-y-z-w quaternions, the instruction in `ep_meta`) reads through
    /// [`KeyMap::robocasa`]; a key map whose actions are not 7 wide is refused.
    #[test]
    fn reads_robocasa_names_through_the_key_map() {
        let out = tmp("robocasa");
        let t = 2;
        {
            let h = File::create(&out).unwrap();
            let data = h.create_group("data").unwrap();
            write_str_attr(&data, "env_args", r#"{"env_name": "OpenDrawer", "type": 1, "env_kwargs": {}}"#, "t").unwrap();
            let g = data.create_group("demo_0").unwrap();
            let obs = g.create_group("obs").unwrap();
            let ad = g.create_group("action_dict").unwrap();
            put(&g, "actions", &vec![9.0f64; t * 12], &[t, 12], &[t, 12], "t").unwrap();
            put(&ad, "rel_pos", &[0.1f32, 0.2, 0.3, 1.1, 1.2, 1.3], &[t, 3], &[t, 3], "t").unwrap();
            put(&ad, "rel_rot_axis_angle", &[0.4f32, 0.5, 0.6, 1.4, 1.5, 1.6], &[t, 3], &[t, 3], "t").unwrap();
            put(&ad, "gripper", &[-1.0f32, 1.0], &[t, 1], &[t, 1], "t").unwrap();
            for (c, cam) in ["robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand"].iter().enumerate() {
                put(&obs, &format!("{cam}_image"), &vec![c as u8; t * 4 * 4 * 3], &[t, 4, 4, 3], &[1, 4, 4, 3], "t").unwrap();
            }
            put(&obs, "robot0_eef_pos", &vec![0.5f64; t * 3], &[t, 3], &[t, 3], "t").unwrap();
            put(&obs, "robot0_eef_quat", &[0.1f64, 0.2, 0.3, 0.9, 0.0, 0.0, 0.0, 1.0], &[t, 4], &[t, 4], "t").unwrap();
            put(&obs, "robot0_gripper_qpos", &vec![0.02f64; t * 2], &[t, 2], &[t, 2], "t").unwrap();
            put(&obs, "robot0_joint_pos", &vec![0.0f64; t * 7], &[t, 7], &[t, 7], "t").unwrap();
            put(&g, "states", &vec![0.0f64; t * 5], &[t, 5], &[t, 5], "t").unwrap();
            put(&g, "rewards", &vec![0.0f64; t], &[t], &[t], "t").unwrap();
            put(&g, "dones", &vec![0i64; t], &[t], &[t], "t").unwrap();
            write_str_attr(&g, "model_file", "<mujoco/>", "t").unwrap();
            write_str_attr(&g, "ep_meta", r#"{"lang": "open the left drawer", "layout_id": 3}"#, "t").unwrap();
            write_i64_attr(&g, "num_samples", t as i64, "t").unwrap();
        }
        let f = DemoFile::open(&out).unwrap();
        let ep = f.read_demo_with(0, &KeyMap::robocasa()).unwrap();
        assert_eq!(ep.cameras, ["robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand"]);
        assert_eq!(ep.images[2][0], 2);
        assert_eq!(ep.actions, [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, -1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.0]);
        assert_eq!(ep.eef_quat, [0.9, 0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0], "x-y-z-w becomes w-x-y-z");
        assert_eq!(ep.lang, "open the left drawer");
        assert_eq!(ep.num_points, 0);
        // Our names are not there.
        let err = f.read_demo_with(0, &KeyMap::default()).unwrap_err().to_string();
        assert!(err.contains("data/demo_0/actions") && err.contains("12 columns") && err.contains("expected 7"), "{err}");
        let keys = KeyMap { actions: vec!["action_dict/rel_pos".into()], ..KeyMap::robocasa() };
        let err = f.read_demo_with(0, &keys).unwrap_err().to_string();
        assert!(err.contains("3 columns") && err.contains("action_dict/rel_pos (3)"), "{err}");
        let keys = KeyMap { actions: KeyMap::robocasa().actions, ..KeyMap::default() };
        let err = f.read_demo_with(0, &keys).unwrap_err().to_string();
        assert!(err.contains("missing") && err.contains("left_agentview_image"), "{err}");
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    #[test]
    fn partial_survives_and_resumes() {
        let out = tmp("resume");
        {
            let mut w = DemoWriter::create(&out, &env()).unwrap();
            w.write_demo(&episode(2, 1)).unwrap();
            // Simulate a crash inside demo_1: its group exists but num_samples was never written.
            w.data.create_group("demo_1").unwrap();
            w.file.flush().unwrap();
            // Dropped without finish, as on a crash.
        }
        assert!(!out.exists());
        let err = DemoWriter::create(&out, &env()).err().unwrap().to_string();
        assert!(err.contains("--resume"), "{err}");
        let mut e2 = env();
        e2.image_height = 8;
        assert!(DemoWriter::resume(&out, &e2).is_err(), "a different set-up must not be resumed");
        let mut w = DemoWriter::resume(&out, &env()).unwrap();
        assert_eq!(w.num_demos(), 1);
        assert_eq!(w.last_seed(), Some(101));
        assert_eq!(w.write_demo(&episode(4, 2)).unwrap(), 1);
        w.finish().unwrap();
        let f = DemoFile::open(&out).unwrap();
        assert_eq!(f.len(), 2);
        assert_eq!(f.read_demo(1).unwrap().len(), 4);
        assert_eq!(f.total(), Some(6));
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    /// A file shaped like robomimic's (f64 actions and proprio, one `agentview` camera from
    /// `env_kwargs`, no depth or point cloud, no `lang`) reads, with the optional parts empty.
    #[test]
    fn reads_robomimic_style_file() {
        let out = tmp("robomimic");
        {
            let h = File::create(&out).unwrap();
            let data = h.create_group("data").unwrap();
            write_str_attr(&data, "env_args", r#"{"env_name": "Lift", "type": 1, "env_kwargs": {"camera_names": ["agentview"]}}"#, "t").unwrap();
            let g = data.create_group("demo_0").unwrap();
            let obs = g.create_group("obs").unwrap();
            let t = 3;
            put(&g, "actions", &vec![0.5f64; t * 7], &[t, 7], &[t, 7], "t").unwrap();
            put(&g, "states", &vec![1.0f64; t * 9], &[t, 9], &[t, 9], "t").unwrap();
            put(&g, "rewards", &vec![0.0f64; t], &[t], &[t], "t").unwrap();
            put(&g, "dones", &vec![0i64; t], &[t], &[t], "t").unwrap();
            put(&obs, "agentview_image", &vec![9u8; t * 6 * 6 * 3], &[t, 6, 6, 3], &[1, 6, 6, 3], "t").unwrap();
            put(&obs, "robot0_eye_in_hand_image", &vec![1u8; t * 6 * 6 * 3], &[t, 6, 6, 3], &[1, 6, 6, 3], "t").unwrap();
            put(&obs, "robot0_eef_pos", &vec![0.1f64; t * 3], &[t, 3], &[t, 3], "t").unwrap();
            put(&obs, "robot0_eef_quat", &vec![0.0f64; t * 4], &[t, 4], &[t, 4], "t").unwrap();
            put(&obs, "robot0_gripper_qpos", &vec![0.0f64; t * 2], &[t, 2], &[t, 2], "t").unwrap();
            put(&obs, "robot0_joint_pos", &vec![0.0f64; t * 7], &[t, 7], &[t, 7], "t").unwrap();
            write_str_attr(&g, "model_file", "<mujoco/>", "t").unwrap();
            write_i64_attr(&g, "num_samples", t as i64, "t").unwrap();
        }
        let ep = DemoFile::open(&out).unwrap().read_demo(0).unwrap();
        assert_eq!(ep.cameras, ["agentview"], "env_kwargs.camera_names picks the cameras");
        assert_eq!((ep.len(), ep.height, ep.width, ep.num_points, ep.state_dim), (3, 6, 6, 0, 9));
        assert!(ep.depths[0].is_empty() && ep.point_cloud.is_empty() && ep.lang.is_empty());
        assert_eq!(ep.actions[0], 0.5);
        assert!((ep.eef_pos[0] - 0.1).abs() < 1e-7);
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }

    #[test]
    fn reader_names_missing_keys_and_bad_shapes() {
        let out = tmp("bad");
        {
            let h = File::create(&out).unwrap();
            let g = h.create_group("data/demo_0").unwrap();
            let obs = g.create_group("obs").unwrap();
            put(&g, "actions", &[0f32; 14], &[2, 7], &[2, 7], "t").unwrap();
            put(&obs, "agentview_image", &[0u8; 2 * 4 * 4 * 3], &[2, 4, 4, 3], &[1, 4, 4, 3], "t").unwrap();
            put(&obs, "robot0_eef_pos", &[0f32; 8], &[2, 4], &[2, 4], "t").unwrap();
        }
        let f = DemoFile::open(&out).unwrap();
        let err = f.read_demo(0).unwrap_err().to_string();
        assert!(err.contains("robot0_eef_pos") && err.contains("[2, 4]") && err.contains("[T, 3]"), "{err}");
        drop(f);
        {
            let h = File::open_rw(&out).unwrap();
            let obs = h.group("data/demo_0/obs").unwrap();
            obs.unlink("robot0_eef_pos").unwrap();
        }
        let err = DemoFile::open(&out).unwrap().read_demo(0).unwrap_err().to_string();
        assert!(err.contains("missing") && err.contains("robot0_eef_pos"), "{err}");
        assert!(DemoFile::open(Path::new("/nonexistent/x.hdf5")).is_err());
        std::fs::remove_dir_all(out.parent().unwrap()).ok();
    }
}
