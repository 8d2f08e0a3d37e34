//! RGB-D cameras: renders the MJCF's named cameras headless (Mesa EGL through mujoco-rs's
//! `renderer` feature) and returns each view's RGB, metric depth, intrinsics and extrinsics.
//!
//! Conventions (MuJoCo's): a camera looks along its local -z with +y up and +x right; `cam_xmat`
//! maps camera-frame vectors to world. Images are row-major with row 0 at the top (the renderer
//! flips OpenGL's bottom-up rows). Depth is the distance along the optical axis in metres,
//! linearised by the renderer from the depth buffer with the model's near/far planes
//! (`vis.map.znear/zfar * stat.extent`); background pixels come back at `far`.
//!
//! For exact depth and speed the MJCF should set `<visual><quality offsamples="0"
//! shadowsize="0"/>`: multisampling blends depth across edges, and the default 4096 shadow map makes
//! a 128x128 frame about 40x slower on llvmpipe.

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::traits::ModelType;

use super::spec::CAMERA_NAMES;

/// Errors of camera set-up and rendering.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// A requested camera is not in the model.
    #[error("camera `{name}` is not in the model; its cameras are {available:?}")]
    UnknownCamera {
        /// The requested name.
        name: String,
        /// The model's camera names.
        available: Vec<String>,
    },
    /// The image is larger than the model's offscreen buffer, or empty.
    #[error("image size {width}x{height} is not possible: {why}")]
    Size {
        /// Requested width.
        width: usize,
        /// Requested height.
        height: usize,
        /// Why not.
        why: String,
    },
    /// The GL context or a render call failed.
    #[error("rendering failed (headless EGL: needs libegl1, libegl-mesa0, libgl1-mesa-dri): {0}")]
    Render(String),
}

/// Which cameras to render and at what size.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// MJCF camera names, in output order.
    pub names: Vec<String>,
    /// Image width in pixels.
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Most slices around a rendered cylinder/sphere/capsule (MuJoCo's default is 28).
    pub slices: i32,
    /// Most stacks along a rendered sphere/capsule (MuJoCo's default is 16).
    pub stacks: i32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            names: CAMERA_NAMES.iter().map(|s| s.to_string()).collect(),
            width: 128,
            height: 128,
            slices: 12,
            stacks: 6,
        }
    }
}

impl CameraConfig {
    /// The three kitchen cameras at `size` x `size`.
    pub fn square(size: usize) -> Self {
        CameraConfig { width: size, height: size, ..Default::default() }
    }
}

/// Pinhole intrinsics in pixels; pixel (u, v)'s centre is at (u + 0.5, v + 0.5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x (columns).
    pub fx: f32,
    /// Focal length along y (rows).
    pub fy: f32,
    /// Principal point column.
    pub cx: f32,
    /// Principal point row.
    pub cy: f32,
}

impl Intrinsics {
    /// Intrinsics of MuJoCo's perspective camera with vertical field of view `fovy_deg` (MuJoCo
    /// derives the horizontal one from the aspect ratio, so pixels are square: fx = fy).
    pub fn from_fovy(fovy_deg: f64, width: usize, height: usize) -> Self {
        let fy = (height as f64 / 2.0) / (fovy_deg.to_radians() / 2.0).tan();
        Intrinsics { fx: fy as f32, fy: fy as f32, cx: width as f32 / 2.0, cy: height as f32 / 2.0 }
    }
}

/// A rigid transform: `world = rot * local + pos`, `rot` row-major (as MuJoCo's `xmat`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Translation.
    pub pos: [f64; 3],
    /// Rotation, row-major 3x3.
    pub rot: [f64; 9],
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Pose = Pose { pos: [0.0; 3], rot: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0] };

    /// Maps a local point to the parent frame.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rot;
        [
            r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + self.pos[0],
            r[3] * p[0] + r[4] * p[1] + r[5] * p[2] + self.pos[1],
            r[6] * p[0] + r[7] * p[1] + r[8] * p[2] + self.pos[2],
        ]
    }

    /// The inverse transform (rotation transposed).
    pub fn inverse(&self) -> Pose {
        let r = &self.rot;
        let rt = [r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8]];
        let p = self.pos;
        let pos = [
            -(rt[0] * p[0] + rt[1] * p[1] + rt[2] * p[2]),
            -(rt[3] * p[0] + rt[4] * p[1] + rt[5] * p[2]),
            -(rt[6] * p[0] + rt[7] * p[1] + rt[8] * p[2]),
        ];
        Pose { pos, rot: rt }
    }

    /// `self * other`: apply `other` first, then `self`.
    pub fn compose(&self, other: &Pose) -> Pose {
        let (a, b) = (&self.rot, &other.rot);
        let mut rot = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                rot[i * 3 + j] = (0..3).map(|k| a[i * 3 + k] * b[k * 3 + j]).sum();
            }
        }
        Pose { pos: self.apply(other.pos), rot }
    }
}

/// One rendered view.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    /// MJCF camera name.
    pub name: String,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `[H, W, 3]` RGB, row 0 at the top.
    pub rgb: Vec<u8>,
    /// `[H, W]` depth along the optical axis in metres (`far` where nothing was hit).
    pub depth: Vec<f32>,
    /// Pinhole intrinsics.
    pub intrinsics: Intrinsics,
    /// Camera pose in the world (`cam_xpos`, `cam_xmat`).
    pub extrinsics: Pose,
    /// Near clip plane (metres).
    pub near: f32,
    /// Far clip plane (metres); depth at or beyond it means "no surface".
    pub far: f32,
}

/// The renderer and camera ids for one model; reuse it across steps (set-up costs 35-65 ms).
pub struct Cameras {
    renderer: MjRenderer,
    ids: Vec<usize>,
    fovy: Vec<f64>,
    config: CameraConfig,
    near: f32,
    far: f32,
}

impl std::fmt::Debug for Cameras {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Cameras").field("config", &self.config).field("ids", &self.ids).finish()
    }
}

/// Names of all cameras in `model`, by id.
pub fn camera_names(model: &MjModel) -> Vec<String> {
    (0..model.ffi().ncam as usize)
        .map(|i| model.id_to_name(MjtObjBase::mjOBJ_CAMERA, i).unwrap_or("").to_string())
        .collect()
}

/// The world pose of body `name` (`xpos`, `xmat`) as of the last forward/step, if it exists.
pub fn body_pose<M: ModelType>(data: &MjData<M>, name: &str) -> Option<Pose> {
    let id = data.model().name_to_id(MjtObjBase::mjOBJ_BODY, name)?;
    Some(Pose { pos: data.xpos()[id], rot: data.xmat()[id] })
}

impl Cameras {
    /// Opens a headless renderer for `model` and resolves the camera names.
    pub fn new(model: &MjModel, config: &CameraConfig) -> Result<Self, CameraError> {
        let (w, h) = (config.width, config.height);
        let global = &model.vis().global;
        let (ow, oh) = (global.offwidth as usize, global.offheight as usize);
        if w == 0 || h == 0 {
            return Err(CameraError::Size { width: w, height: h, why: "width and height must be > 0".into() });
        }
        if w > ow || h > oh {
            return Err(CameraError::Size {
                width: w,
                height: h,
                why: format!("the model's offscreen buffer is {ow}x{oh}; raise <visual><global offwidth/offheight>"),
            });
        }
        let available = camera_names(model);
        let mut ids = Vec::new();
        let mut fovy = Vec::new();
        for name in &config.names {
            let id = model
                .name_to_id(MjtObjBase::mjOBJ_CAMERA, name)
                .ok_or_else(|| CameraError::UnknownCamera { name: name.clone(), available: available.clone() })?;
            ids.push(id);
            fovy.push(model.cam_fovy()[id]);
        }
        // The crate tries EGL devices in turn (Mesa's software device on a CPU machine); without
        // the winit fallback feature there is no display dependency at all.
        // The GL context tessellates builtin shapes from `vis.quality` when it is created. The
        // defaults (28 slices x 16 stacks per cylinder/sphere, 4x4 quads per box face) put
        // ~100k triangles in a kitchen view, which costs llvmpipe ~15 ms per 128x128 frame; at
        // this image size a coarser mesh looks the same. Only the context sees the copy.
        let mut gl_model = model.clone();
        {
            let q = &mut gl_model.vis_mut().quality;
            q.numslices = q.numslices.min(config.slices);
            q.numstacks = q.numstacks.min(config.stacks);
            q.numquads = 1;
        }
        let renderer = MjRenderer::builder()
            .width(w as u32)
            .height(h as u32)
            .rgb(true)
            .depth(true)
            .build(&gl_model)
            .map_err(|e| CameraError::Render(e.to_string()))?;
        let map = &model.vis().map;
        let extent = model.stat().extent as f32;
        Ok(Cameras { renderer, ids, fovy, config: config.clone(), near: map.znear * extent, far: map.zfar * extent })
    }

    /// The configuration this was opened with.
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// Near and far clip planes in metres.
    pub fn clip(&self) -> (f32, f32) {
        (self.near, self.far)
    }

    /// Renders every camera at the current state of `data` (call after `mj_forward`/`mj_step`).
    pub fn render<M: ModelType>(&mut self, data: &mut MjData<M>) -> Result<Vec<CameraImage>, CameraError> {
        let mut out = Vec::with_capacity(self.ids.len());
        for i in 0..self.ids.len() {
            out.push(self.render_one(data, i)?);
        }
        Ok(out)
    }

    /// Renders camera `index` of the configuration.
    pub fn render_one<M: ModelType>(&mut self, data: &mut MjData<M>, index: usize) -> Result<CameraImage, CameraError> {
        let id = *self.ids.get(index).ok_or_else(|| CameraError::UnknownCamera {
            name: format!("#{index}"),
            available: self.config.names.clone(),
        })?;
        let (w, h) = (self.config.width, self.config.height);
        self.renderer.set_camera(MjvCamera::new_fixed(id));
        self.renderer.sync_data(data).map_err(|e| CameraError::Render(e.to_string()))?;
        self.renderer.render().map_err(|e| CameraError::Render(e.to_string()))?;
        let rgb = self.renderer.rgb_flat().ok_or_else(|| CameraError::Render("RGB output disabled".into()))?;
        let depth = self.renderer.depth_flat().ok_or_else(|| CameraError::Render("depth output disabled".into()))?;
        Ok(CameraImage {
            name: self.config.names[index].clone(),
            width: w,
            height: h,
            rgb: rgb.to_vec(),
            depth: depth.to_vec(),
            intrinsics: Intrinsics::from_fovy(self.fovy[index], w, h),
            extrinsics: Pose { pos: data.cam_xpos()[id], rot: data.cam_xmat()[id] },
            near: self.near,
            far: self.far,
        })
    }
}

/// A tiny MJCF with the kitchen's three camera names and a `robot0_base` body, for tests and
/// benches that must not depend on the full kitchen.
pub const TEST_SCENE: &str = r#"
<mujoco model="camera_test">
  <visual>
    <global offwidth="256" offheight="256"/>
    <quality offsamples="0" shadowsize="0"/>
    <map znear="0.01" zfar="50"/>
  </visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.8 0.8 0.8 1"/>
    <geom name="table" type="box" pos="0.6 0 0.4" size="0.4 0.6 0.02" rgba="0.6 0.4 0.2 1"/>
    <body name="cube" pos="0.6 0 0.47">
      <freejoint/>
      <geom type="box" size="0.05 0.05 0.05" rgba="1 0 0 1"/>
    </body>
    <body name="robot0_base" pos="0 0 0.4" euler="0 0 30">
      <geom type="cylinder" size="0.08 0.2" pos="0 0 -0.2" rgba="0.2 0.2 0.2 1"/>
      <body name="hand" pos="0.3 0 0.4">
        <joint name="lift" type="slide" axis="0 0 1" range="-0.2 0.2"/>
        <geom type="box" size="0.03 0.03 0.03" rgba="0.1 0.1 0.9 1"/>
        <site name="robot0_eef" group="5"/>
        <camera name="eye_in_hand" pos="0 0 -0.04" xyaxes="0 -1 0 1 0 0" fovy="75"/>
      </body>
    </body>
    <camera name="left_agentview" pos="0.6 0.9 1.2" xyaxes="-1 0 0 0 -0.6 0.8" fovy="60"/>
    <camera name="right_agentview" pos="0.6 -0.9 1.2" xyaxes="1 0 0 0 0.6 0.8" fovy="60"/>
    <camera name="top" pos="0.6 0 2.0" xyaxes="1 0 0 0 1 0" fovy="45"/>
  </worldbody>
</mujoco>
"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_inverse_and_compose() {
        let c = (0.3f64).cos();
        let s = (0.3f64).sin();
        let p = Pose { pos: [1.0, -2.0, 0.5], rot: [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0] };
        let x = [0.2, 0.7, -1.1];
        let back = p.inverse().apply(p.apply(x));
        for k in 0..3 {
            assert!((back[k] - x[k]).abs() < 1e-12);
        }
        let id = p.compose(&p.inverse());
        for k in 0..9 {
            assert!((id.rot[k] - Pose::IDENTITY.rot[k]).abs() < 1e-12);
        }
    }

    #[test]
    fn fovy_intrinsics() {
        let k = Intrinsics::from_fovy(90.0, 128, 64);
        assert!((k.fy - 32.0).abs() < 1e-4 && (k.fx - 32.0).abs() < 1e-4);
        assert_eq!((k.cx, k.cy), (64.0, 32.0));
    }

    /// Renders the test scene headless; checks the top camera sees the table at the right depth.
    #[test]
    fn renders_rgb_and_metric_depth() {
        let model = MjModel::from_xml_string(TEST_SCENE).unwrap();
        let mut data = MjData::new(&model);
        data.forward();
        let cfg = CameraConfig { names: vec!["top".into(), "left_agentview".into()], width: 64, height: 48, ..Default::default() };
        let mut cams = Cameras::new(&model, &cfg).unwrap();
        let views = cams.render(&mut data).unwrap();
        assert_eq!(views.len(), 2);
        let top = &views[0];
        assert_eq!((top.rgb.len(), top.depth.len()), (64 * 48 * 3, 64 * 48));
        // The top camera at z = 2.0 looks straight down; a pixel near the centre but off the cube
        // sees the table top at z = 0.42: depth 1.58 m.
        let (u, v) = (32 + 12, 24);
        let d = top.depth[v * 64 + u];
        assert!((d - 1.58).abs() < 5e-3, "depth {d}");
        // The cube (red) is under the image centre.
        let c = (24 * 64 + 32) * 3;
        assert!(top.rgb[c] as i32 > top.rgb[c + 1] as i32 + 100 && top.rgb[c + 1] == top.rgb[c + 2], "centre colour {:?}", &top.rgb[c..c + 3]);
        assert!((top.extrinsics.pos[2] - 2.0).abs() < 1e-9);
        let bad = CameraConfig { names: vec!["nope".into()], width: 8, height: 8, ..Default::default() };
        let err = Cameras::new(&model, &bad).unwrap_err().to_string();
        assert!(err.contains("nope") && err.contains("eye_in_hand"), "{err}");
        let big = CameraConfig { width: 512, height: 512, ..Default::default() };
        assert!(Cameras::new(&model, &big).unwrap_err().to_string().contains("offscreen"));
    }
}
