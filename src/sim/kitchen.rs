//! Kitchen generator: a seed and a split give an MJCF scene plus a [`Layout`] that records where
//! every fixture ended up (the experts and success predicates read it).
//!
//! World frame: x to the robot's right, y away from the robot into the counter, z up. The counter
//! front face is at y = 0, its top at z = 0.9. Four counter-top slots (x = -0.6, -0.2, 0.2, 0.6)
//! hold the sink, stove, microwave and coffee machine in a style-dependent order; two wall cabinets
//! (one single-door, one double-door) hang above the counter back; two drawers sit under the top.
//! Everything is kept within about 0.9 m of the robot shoulder so the fixed arm reaches it.

use super::rng::Rng;
use super::Split;
use std::fmt::Write as _;

/// Height of the counter top surface (m).
pub const COUNTER_Z: f64 = 0.90;
/// x centres of the four counter-top slots.
pub const SLOT_X: [f64; 4] = [-0.6, -0.2, 0.2, 0.6];
/// Number of pick-and-place objects (besides the mug) in every kitchen.
pub const NUM_OBJECTS: usize = 3;

/// An axis-aligned box in world coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Aabb {
    /// Minimum corner.
    pub lo: [f64; 3],
    /// Maximum corner.
    pub hi: [f64; 3],
}

impl Aabb {
    /// Whether `p` lies inside the box.
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| p[i] >= self.lo[i] && p[i] <= self.hi[i])
    }

    /// Centre of the box.
    pub fn center(&self) -> [f64; 3] {
        [0.5 * (self.lo[0] + self.hi[0]), 0.5 * (self.lo[1] + self.hi[1]), 0.5 * (self.lo[2] + self.hi[2])]
    }
}

/// Counter-top fixture kinds that occupy a slot.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SlotFixture {
    /// Sink basin with faucet handle and spout.
    Sink,
    /// Stove with four burners and knobs.
    Stove,
    /// Microwave with door and start/stop buttons.
    Microwave,
    /// Coffee machine with button and mug holder.
    Coffee,
}

/// A hinged door (joint name, hinge position, which way it opens).
#[derive(Clone, Debug)]
pub struct Door {
    /// Hinge joint name.
    pub joint: String,
    /// Site at the handle bar centre.
    pub handle_site: String,
    /// Hinge axis position (x, y) in the world.
    pub hinge_xy: [f64; 2],
    /// +1 when hinged on the left edge (door extends to +x), -1 when hinged on the right.
    pub side: f64,
    /// Upper limit of the hinge range (rad); closed is 0.
    pub range: f64,
}

/// A wall cabinet.
#[derive(Clone, Debug)]
pub struct Cabinet {
    /// Interior volume (for "inside the cabinet").
    pub interior: Aabb,
    /// Its doors (one or two).
    pub doors: Vec<Door>,
}

/// A drawer under the counter top.
#[derive(Clone, Debug)]
pub struct Drawer {
    /// Slide joint name (positive = open, towards the robot).
    pub joint: String,
    /// Site at the handle bar centre.
    pub handle_site: String,
    /// Slide travel (m).
    pub travel: f64,
    /// "left" or "right", for the instruction.
    pub side_name: &'static str,
}

/// The sink: basin plus two vertical-axis levers (faucet handle and swivel spout).
#[derive(Clone, Debug)]
pub struct Sink {
    /// Basin interior.
    pub basin: Aabb,
    /// Handle hinge axis (x, y).
    pub handle_axis: [f64; 2],
    /// Spout hinge axis (x, y).
    pub spout_axis: [f64; 2],
}

/// The stove.
#[derive(Clone, Debug)]
pub struct Stove {
    /// Burner top centres, in knob order.
    pub burners: [[f64; 3]; 4],
    /// Burner names ("front left", ...), in knob order.
    pub burner_names: [&'static str; 4],
    /// Stove top area (for "on the stove").
    pub top: Aabb,
}

/// The microwave.
#[derive(Clone, Debug)]
pub struct Microwave {
    /// Cooking chamber.
    pub interior: Aabb,
    /// Its door.
    pub door: Door,
}

/// The coffee machine.
#[derive(Clone, Debug)]
pub struct Coffee {
    /// Centre of the holder plate's top surface.
    pub holder_top: [f64; 3],
}

/// Object categories built from primitives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Category {
    /// Sphere with a stem.
    Apple,
    /// Sphere.
    Orange,
    /// Ellipsoid lying down.
    Lemon,
    /// Cylinder.
    Can,
    /// Cylinder with neck and cap.
    Bottle,
    /// Cylinder.
    Cup,
    /// Box carton.
    Cereal,
    /// Cube.
    Block,
    /// Capsule lying down.
    Banana,
    /// Thin capsule with leaves.
    Carrot,
    /// Small ellipsoid lying down.
    Egg,
    /// Cylinder with lid.
    Jar,
    /// Flat box.
    Soap,
    /// Box.
    Sponge,
    /// Disc with a ring of walls.
    Bowl,
    /// Ellipsoid with stem.
    Pepper,
    /// Flattened ellipsoid.
    Potato,
    /// Fat capsule.
    Corn,
    /// Small sphere.
    Tomato,
    /// Tall box with a roof.
    Milk,
}

/// All categories, in a fixed order.
pub const CATEGORIES: [Category; 20] = [
    Category::Apple,
    Category::Orange,
    Category::Lemon,
    Category::Can,
    Category::Bottle,
    Category::Cup,
    Category::Cereal,
    Category::Block,
    Category::Banana,
    Category::Carrot,
    Category::Egg,
    Category::Jar,
    Category::Soap,
    Category::Sponge,
    Category::Bowl,
    Category::Pepper,
    Category::Potato,
    Category::Corn,
    Category::Tomato,
    Category::Milk,
];

impl Category {
    /// Lower-case name used in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Category::Apple => "apple",
            Category::Orange => "orange",
            Category::Lemon => "lemon",
            Category::Can => "can",
            Category::Bottle => "bottle",
            Category::Cup => "cup",
            Category::Cereal => "cereal box",
            Category::Block => "block",
            Category::Banana => "banana",
            Category::Carrot => "carrot",
            Category::Egg => "egg",
            Category::Jar => "jar",
            Category::Soap => "soap bar",
            Category::Sponge => "sponge",
            Category::Bowl => "bowl",
            Category::Pepper => "pepper",
            Category::Potato => "potato",
            Category::Corn => "corn",
            Category::Tomato => "tomato",
            Category::Milk => "milk carton",
        }
    }
}

/// One colour name with its train and eval shades (disjoint, so eval instances are unseen).
struct Colour {
    name: &'static str,
    train: [f64; 3],
    eval: [f64; 3],
}

const COLOURS: [Colour; 12] = [
    Colour { name: "red", train: [0.85, 0.10, 0.10], eval: [0.65, 0.05, 0.12] },
    Colour { name: "green", train: [0.15, 0.70, 0.20], eval: [0.30, 0.55, 0.10] },
    Colour { name: "blue", train: [0.15, 0.30, 0.85], eval: [0.10, 0.15, 0.60] },
    Colour { name: "yellow", train: [0.95, 0.85, 0.15], eval: [0.85, 0.75, 0.35] },
    Colour { name: "orange", train: [0.95, 0.50, 0.10], eval: [0.80, 0.40, 0.20] },
    Colour { name: "purple", train: [0.55, 0.20, 0.70], eval: [0.40, 0.10, 0.50] },
    Colour { name: "white", train: [0.92, 0.92, 0.90], eval: [0.82, 0.84, 0.86] },
    Colour { name: "black", train: [0.08, 0.08, 0.08], eval: [0.18, 0.16, 0.15] },
    Colour { name: "brown", train: [0.50, 0.30, 0.15], eval: [0.40, 0.25, 0.18] },
    Colour { name: "pink", train: [0.95, 0.55, 0.70], eval: [0.85, 0.45, 0.55] },
    Colour { name: "grey", train: [0.50, 0.50, 0.52], eval: [0.62, 0.60, 0.58] },
    Colour { name: "teal", train: [0.10, 0.60, 0.60], eval: [0.15, 0.45, 0.50] },
];

/// Cabinet / counter colour schemes: (cabinet body, counter top, handle metal). Disjoint per split.
const TRAIN_SCHEMES: [[[f64; 3]; 3]; 4] = [
    [[0.85, 0.82, 0.75], [0.30, 0.30, 0.32], [0.70, 0.70, 0.72]],
    [[0.55, 0.38, 0.22], [0.90, 0.88, 0.85], [0.20, 0.20, 0.20]],
    [[0.30, 0.40, 0.55], [0.80, 0.80, 0.78], [0.85, 0.75, 0.45]],
    [[0.92, 0.92, 0.92], [0.45, 0.35, 0.28], [0.60, 0.60, 0.62]],
];
const EVAL_SCHEMES: [[[f64; 3]; 3]; 2] = [
    [[0.35, 0.50, 0.35], [0.20, 0.22, 0.25], [0.80, 0.80, 0.82]],
    [[0.70, 0.30, 0.25], [0.95, 0.93, 0.88], [0.30, 0.30, 0.30]],
];

/// A pick-and-place object (or the mug) in the scene.
#[derive(Clone, Debug)]
pub struct ObjectInfo {
    /// Body name (its free joint is `<name>_joint`).
    pub name: String,
    /// Category.
    pub category: Category,
    /// Colour word.
    pub colour: &'static str,
    /// RGB actually used (train and eval shades differ).
    pub rgb: [f64; 3],
    /// Size scale applied to the category's base dimensions.
    pub scale: f64,
    /// Height of the object when resting (body origin is at the bottom centre).
    pub height: f64,
    /// Half width across the grasp direction (x when the long axis is along y).
    pub half_width: f64,
}

impl ObjectInfo {
    /// Description used in instructions, e.g. "red apple".
    pub fn description(&self) -> String {
        format!("{} {}", self.colour, self.category.name())
    }

    /// A key naming the instance (category, shade, size), for the train/eval disjointness test.
    pub fn instance_key(&self) -> String {
        format!(
            "{:?}|{:.3},{:.3},{:.3}|{:.4}",
            self.category, self.rgb[0], self.rgb[1], self.rgb[2], self.scale
        )
    }
}

/// Where everything is in one generated kitchen.
#[derive(Clone, Debug)]
pub struct Layout {
    /// Layout style id (train and eval use disjoint ids).
    pub style: u32,
    /// Fixture in each counter slot.
    pub slots: [SlotFixture; 4],
    /// Colour scheme index within the split's list.
    pub scheme: usize,
    /// Front strip of the counter where objects rest ("the counter").
    pub counter: Aabb,
    /// Wall cabinet with one door.
    pub single_cab: Cabinet,
    /// Wall cabinet with two doors.
    pub double_cab: Cabinet,
    /// The two drawers (left one first).
    pub drawers: Vec<Drawer>,
    /// Sink.
    pub sink: Sink,
    /// Stove.
    pub stove: Stove,
    /// Microwave.
    pub microwave: Microwave,
    /// Coffee machine.
    pub coffee: Coffee,
    /// Pick-and-place objects.
    pub objects: Vec<ObjectInfo>,
    /// The mug.
    pub mug: ObjectInfo,
}

impl Layout {
    /// x centre of the slot holding `f`.
    pub fn slot_x(&self, f: SlotFixture) -> f64 {
        let i = self.slots.iter().position(|s| *s == f).unwrap_or(0);
        SLOT_X[i]
    }
}

/// A generated kitchen: the MJCF text and its layout.
#[derive(Clone, Debug)]
pub struct Kitchen {
    /// The complete MJCF model.
    pub mjcf: String,
    /// Fixture positions and object descriptions.
    pub layout: Layout,
}

fn rgba(c: [f64; 3]) -> String {
    format!("{:.3} {:.3} {:.3} 1", c[0], c[1], c[2])
}

fn v3(p: [f64; 3]) -> String {
    format!("{:.4} {:.4} {:.4}", p[0], p[1], p[2])
}

/// The MJCF geom group of collision boxes whose look is drawn by a merged mesh instead
/// ([`BoxMeshes`]). MuJoCo's default `mjvOption` draws groups 0-2 only, so the cameras skip them.
pub const HIDDEN_GROUP: u32 = 3;

/// Rounds to the 4 decimals the MJCF is written with, so a merged mesh's corners sit exactly on
/// the collision box that the simulator sees.
fn r4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

/// Axis-aligned boxes of one body, merged per colour into one visual mesh each.
///
/// llvmpipe spends about 10 us of fixed cost on each geom MuJoCo draws, whatever its size (a
/// kitchen view of 137 draws cost 2.3 ms at 128x128 and 1.6 ms at 32x32; BENCHMARKS.md, session
/// 19). So every axis-aligned box of a body is written twice: as the collision box in
/// [`HIDDEN_GROUP`] (the physics is unchanged), and as 12 triangles of a mesh that holds all the
/// body's boxes of that colour (`class="vis"`: no contacts, no mass), which the cameras draw in
/// one call. Each face has its own vertices and normal, so the merged mesh renders as the boxes
/// did (`kitchen::tests`).
/// The `<mesh>` assets the merged box sets write, named `vis0`, `vis1`, ... in order.
#[derive(Debug, Default)]
struct MeshAssets {
    xml: String,
    count: usize,
}

#[derive(Debug, Default)]
struct BoxMeshes {
    /// Per colour (as written to `rgba`): corner-min and corner-max of each box.
    boxes: Vec<(String, Vec<([f64; 3], [f64; 3])>)>,
}

impl BoxMeshes {
    /// A box geom at `pos` with half-sizes `size` in the current body's frame.
    fn add(&mut self, x: &mut String, name: Option<&str>, pos: [f64; 3], size: [f64; 3], col: [f64; 3]) {
        let name = name.map(|n| format!(r#" name="{n}""#)).unwrap_or_default();
        let colour = rgba(col);
        let _ = writeln!(x, r#"<geom{name} type="box" pos="{}" size="{}" rgba="{colour}" group="{HIDDEN_GROUP}"/>"#, v3(pos), v3(size));
        let (c, h) = (pos.map(r4), size.map(r4));
        let b = ([c[0] - h[0], c[1] - h[1], c[2] - h[2]], [c[0] + h[0], c[1] + h[1], c[2] + h[2]]);
        match self.boxes.iter_mut().find(|(k, _)| *k == colour) {
            Some((_, v)) => v.push(b),
            None => self.boxes.push((colour, vec![b])),
        }
    }

    /// Writes one mesh geom per colour into the current body of `x` and its `<mesh>` asset into
    /// `assets`; empties the set.
    fn flush(&mut self, x: &mut String, assets: &mut MeshAssets) {
        for (colour, boxes) in self.boxes.drain(..) {
            let id = assets.count;
            assets.count += 1;
            let (mut vert, mut normal, mut face) = (String::new(), String::new(), String::new());
            // Each face gets its own 4 vertices and their normal: MuJoCo would otherwise give a
            // corner one normal for all the faces that meet there, and shade the box's sides
            // as if they faced where its largest face does.
            for (k, (lo, hi)) in boxes.iter().enumerate() {
                // Corner i has x = hi if bit 0, y = hi if bit 1, z = hi if bit 2; each face's
                // corners run counter-clockwise seen from outside.
                const FACES: [([usize; 4], [i8; 3]); 6] = [
                    ([0, 2, 3, 1], [0, 0, -1]),
                    ([4, 5, 7, 6], [0, 0, 1]),
                    ([0, 1, 5, 4], [0, -1, 0]),
                    ([2, 6, 7, 3], [0, 1, 0]),
                    ([0, 4, 6, 2], [-1, 0, 0]),
                    ([1, 3, 7, 5], [1, 0, 0]),
                ];
                for (f, (quad, n)) in FACES.iter().enumerate() {
                    for &i in quad {
                        let p = [if i & 1 == 0 { lo[0] } else { hi[0] }, if i & 2 == 0 { lo[1] } else { hi[1] }, if i & 4 == 0 { lo[2] } else { hi[2] }];
                        let _ = write!(vert, "{:.4} {:.4} {:.4} ", p[0], p[1], p[2]);
                        let _ = write!(normal, "{} {} {} ", n[0], n[1], n[2]);
                    }
                    let b = 24 * k + 4 * f;
                    let _ = write!(face, "{} {} {} {} {} {} ", b, b + 1, b + 2, b, b + 2, b + 3);
                }
            }
            let _ = writeln!(assets.xml, r#"<mesh name="vis{id}" vertex="{}" normal="{}" face="{}"/>"#, vert.trim_end(), normal.trim_end(), face.trim_end());
            let _ = writeln!(x, r#"<geom class="vis" type="mesh" mesh="vis{id}" rgba="{colour}"/>"#);
        }
    }
}

/// Centre and half-sizes of the box with min/max corners `lo`, `hi`.
fn centre_half(lo: [f64; 3], hi: [f64; 3]) -> ([f64; 3], [f64; 3]) {
    (std::array::from_fn(|k| (lo[k] + hi[k]) / 2.0), std::array::from_fn(|k| (hi[k] - lo[k]) / 2.0))
}

/// Static box geom in the world body from its min/max corners (drawn by `world`'s merged mesh).
fn wbox(x: &mut String, world: &mut BoxMeshes, name: &str, lo: [f64; 3], hi: [f64; 3], col: [f64; 3]) {
    let (c, h) = centre_half(lo, hi);
    world.add(x, Some(name), c, h, col);
}

/// MJCF `xyaxes` of a camera at `pos` looking at `target`, its x axis level (world z up).
fn look_at(pos: [f64; 3], target: [f64; 3]) -> String {
    let f = {
        let d = [target[0] - pos[0], target[1] - pos[1], target[2] - pos[2]];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        [d[0] / n, d[1] / n, d[2] / n]
    };
    let r = {
        let c: [f64; 3] = [f[1], -f[0], 0.0];
        let n = (c[0] * c[0] + c[1] * c[1]).sqrt();
        [c[0] / n, c[1] / n, 0.0]
    };
    let u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
    format!("{} {}", v3(r), v3(u))
}

fn permutation(idx: usize) -> [SlotFixture; 4] {
    let mut items = vec![SlotFixture::Sink, SlotFixture::Stove, SlotFixture::Microwave, SlotFixture::Coffee];
    let mut out = [SlotFixture::Sink; 4];
    let mut k = idx % 24;
    for (i, slot) in out.iter_mut().enumerate() {
        let f = [6, 2, 1, 1][i];
        let j = k / f;
        k %= f;
        *slot = items.remove(j);
    }
    out
}

/// Style ids reserved for a split: (fixture permutation, mirrored wall cabinets) combinations.
/// Only orders with the microwave in an inner slot are used (its chamber must stay in reach);
/// every fourth of those, starting at the second, is held out for eval.
pub fn split_styles(split: Split) -> Vec<u32> {
    let valid: Vec<usize> = (0..24usize)
        .filter(|&p| {
            let slots = permutation(p);
            matches!(slots.iter().position(|s| *s == SlotFixture::Microwave), Some(1) | Some(2))
        })
        .collect();
    let mut v = Vec::new();
    for (i, p) in valid.into_iter().enumerate() {
        let is_eval = i % 4 == 1;
        if is_eval == (split == Split::Eval) {
            v.push((p * 2) as u32);
            v.push((p * 2 + 1) as u32);
        }
    }
    v
}

/// Base dimensions of a category at scale 1: (height, half width across the grasp).
fn category_dims(c: Category) -> (f64, f64) {
    match c {
        Category::Apple => (0.075, 0.036),
        Category::Orange => (0.072, 0.036),
        Category::Lemon => (0.054, 0.027),
        Category::Can => (0.11, 0.032),
        Category::Bottle => (0.19, 0.030),
        Category::Cup => (0.09, 0.034),
        Category::Cereal => (0.14, 0.030),
        Category::Block => (0.05, 0.025),
        Category::Banana => (0.036, 0.018),
        Category::Carrot => (0.032, 0.016),
        Category::Egg => (0.044, 0.022),
        Category::Jar => (0.095, 0.035),
        Category::Soap => (0.03, 0.025),
        Category::Sponge => (0.04, 0.028),
        Category::Bowl => (0.055, 0.040),
        Category::Pepper => (0.08, 0.034),
        Category::Potato => (0.05, 0.03),
        Category::Corn => (0.044, 0.022),
        Category::Tomato => (0.06, 0.03),
        Category::Milk => (0.17, 0.030),
    }
}

/// Geoms of one object category, inside its body (origin at the bottom centre, long axis on y).
fn object_geoms(x: &mut String, name: &str, c: Category, s: f64, col: [f64; 3]) {
    let g = |x: &mut String, kind: &str, size: [f64; 3], pos: [f64; 3], col: [f64; 3], extra: &str| {
        let _ = writeln!(
            x,
            r#"<geom class="obj" type="{kind}" size="{}" pos="{}" rgba="{}" {extra}/>"#,
            v3(size),
            v3(pos),
            rgba(col)
        );
    };
    let dark = [col[0] * 0.5, col[1] * 0.5, col[2] * 0.5];
    let stem = [0.35, 0.25, 0.1];
    let leaf = [0.2, 0.6, 0.2];
    let _ = name;
    match c {
        Category::Apple | Category::Orange | Category::Tomato => {
            let (h, _) = category_dims(c);
            let r = h / 2.0 * s;
            g(x, "sphere", [r, 0.0, 0.0], [0.0, 0.0, r], col, "");
            // A hidden flat foot keeps round fruit from rolling away when nudged.
            g(x, "cylinder", [r * 0.45, 0.004, 0.0], [0.0, 0.0, 0.004], col, "");
            if c != Category::Orange {
                g(x, "cylinder", [0.004, 0.008, 0.0], [0.0, 0.0, 2.0 * r + 0.004], stem, r#"contype="0" conaffinity="0""#);
            }
        }
        Category::Lemon | Category::Egg | Category::Potato => {
            let (h, w) = category_dims(c);
            let (rz, rx) = (h / 2.0 * s, w * s);
            let ry = if c == Category::Potato { rx * 1.5 } else { rx * 1.45 };
            g(x, "ellipsoid", [rx, ry, rz], [0.0, 0.0, rz], col, "");
            g(x, "box", [rx * 0.4, ry * 0.5, 0.004], [0.0, 0.0, 0.004], col, "");
        }
        Category::Pepper => {
            let r = 0.034 * s;
            let hz = 0.04 * s;
            g(x, "ellipsoid", [r, r, hz], [0.0, 0.0, hz], col, "");
            g(x, "cylinder", [r * 0.5, 0.004, 0.0], [0.0, 0.0, 0.004], col, "");
            g(x, "cylinder", [0.005, 0.01, 0.0], [0.0, 0.0, 2.0 * hz + 0.008], leaf, r#"contype="0" conaffinity="0""#);
        }
        Category::Can | Category::Cup => {
            let (h, w) = category_dims(c);
            g(x, "cylinder", [w * s, h * s / 2.0, 0.0], [0.0, 0.0, h * s / 2.0], col, "");
            if c == Category::Can {
                g(x, "cylinder", [w * s * 0.9, 0.002, 0.0], [0.0, 0.0, h * s + 0.001], [0.8, 0.8, 0.8], r#"contype="0" conaffinity="0""#);
            }
        }
        Category::Bottle => {
            let (r, body) = (0.030 * s, 0.13 * s);
            g(x, "cylinder", [r, body / 2.0, 0.0], [0.0, 0.0, body / 2.0], col, "");
            g(x, "cylinder", [0.013 * s, 0.025 * s, 0.0], [0.0, 0.0, body + 0.025 * s], col, "");
            g(x, "cylinder", [0.015 * s, 0.006 * s, 0.0], [0.0, 0.0, body + 0.05 * s + 0.006 * s], dark, "");
        }
        Category::Jar => {
            let (r, h) = (0.035 * s, 0.08 * s);
            g(x, "cylinder", [r, h / 2.0, 0.0], [0.0, 0.0, h / 2.0], col, "");
            g(x, "cylinder", [r * 1.03, 0.0075 * s, 0.0], [0.0, 0.0, h + 0.0075 * s], dark, "");
        }
        Category::Cereal | Category::Block | Category::Soap | Category::Sponge => {
            let (h, w) = category_dims(c);
            let hy = match c {
                Category::Cereal => 0.05,
                Category::Block => 0.025,
                Category::Soap => 0.04,
                _ => 0.045,
            } * s;
            g(x, "box", [w * s, hy, h * s / 2.0], [0.0, 0.0, h * s / 2.0], col, "");
        }
        Category::Milk => {
            let (w, h) = (0.030 * s, 0.15 * s);
            g(x, "box", [w, w, h / 2.0], [0.0, 0.0, h / 2.0], col, "");
            g(x, "box", [w * 0.95, w * 0.3, 0.01 * s], [0.0, 0.0, h + 0.01 * s], [0.95, 0.95, 0.95], "");
        }
        Category::Banana | Category::Carrot | Category::Corn => {
            let (h, _) = category_dims(c);
            let r = h / 2.0 * s;
            let hl = 0.06 * s;
            g(x, "capsule", [r, hl, 0.0], [0.0, 0.0, r], col, r#"euler="1.5708 0 0""#);
            g(x, "box", [r * 0.6, hl * 0.8, 0.004], [0.0, 0.0, 0.004], col, "");
            if c == Category::Carrot {
                g(x, "cylinder", [0.006, 0.012, 0.0], [0.0, hl + r + 0.01, r], leaf, r#"euler="1.5708 0 0" contype="0" conaffinity="0""#);
            }
        }
        Category::Bowl => {
            let ro = 0.040 * s;
            let h = 0.055 * s;
            g(x, "cylinder", [ro * 0.7, 0.005, 0.0], [0.0, 0.0, 0.005], col, "");
            for k in 0..8 {
                let a = k as f64 * std::f64::consts::PI / 4.0;
                let rm = ro - 0.004;
                let _ = writeln!(
                    x,
                    r#"<geom class="obj" type="box" size="0.004 {:.4} {:.4}" pos="{:.4} {:.4} {:.4}" euler="0 0 {:.4}" rgba="{}"/>"#,
                    ro * 0.42,
                    h / 2.0,
                    rm * a.cos(),
                    rm * a.sin(),
                    h / 2.0,
                    a,
                    rgba(col)
                );
            }
        }
    }
}

fn make_object(name: &str, c: Category, split: Split, rng: &mut Rng, used_colours: &mut Vec<usize>) -> ObjectInfo {
    let mut ci = rng.below(COLOURS.len());
    while used_colours.contains(&ci) {
        ci = (ci + 1) % COLOURS.len();
    }
    used_colours.push(ci);
    let colour = &COLOURS[ci];
    // Train sizes in [0.90, 0.99], eval in [1.01, 1.08]: disjoint instance sizes.
    let scale = match split {
        Split::Train => 0.90 + 0.01 * rng.below(10) as f64,
        Split::Eval => 1.01 + 0.01 * rng.below(8) as f64,
    };
    let (h, w) = category_dims(c);
    let height = match c {
        Category::Bottle => (0.13 + 0.05 + 0.012) * scale,
        Category::Jar => 0.095 * scale,
        Category::Milk => 0.17 * scale,
        Category::Pepper => 0.08 * scale,
        _ => h * scale,
    };
    ObjectInfo {
        name: name.to_string(),
        category: c,
        colour: colour.name,
        rgb: if split == Split::Train { colour.train } else { colour.eval },
        scale,
        height,
        half_width: w * scale,
    }
}

/// Generate the kitchen for `seed` in `split`.
pub fn generate(seed: u64, split: Split) -> Kitchen {
    generate_with_appearance(seed, split, split)
}

/// [`generate`] with the layout (fixture order, wall-cabinet mirroring, hinge side) of `split` and
/// the appearance (cabinet / counter / handle colour scheme, object colours and sizes) of
/// `appearance`. Both draw the same random numbers, so a seed's layout is the same whatever the
/// appearance: `generate_with_appearance(s, Eval, Train)` is seed `s`'s eval kitchen in training
/// colours. A diagnostic (`fpv eval --appearance`) that tells the two halves of the split's shift
/// apart; demos and the benchmark always use [`generate`].
pub fn generate_with_appearance(seed: u64, split: Split, appearance: Split) -> Kitchen {
    let mut rng = Rng::derive(seed, 0x6B69_7463);
    let styles = split_styles(split);
    let style = styles[rng.below(styles.len())];
    let slots = permutation((style / 2) as usize);
    let mirror = style % 2 == 1;
    let schemes: &[[[f64; 3]; 3]] = match appearance {
        Split::Train => &TRAIN_SCHEMES,
        Split::Eval => &EVAL_SCHEMES,
    };
    let scheme = rng.below(schemes.len());
    let [cab_col, top_col, metal] = schemes[scheme];
    let single_left_hinge = rng.below(2) == 0;

    // Objects: three pick-and-place objects of distinct categories, plus the mug.
    let mut cats: Vec<Category> = CATEGORIES.to_vec();
    rng.shuffle(&mut cats);
    let mut used_colours = Vec::new();
    let objects: Vec<ObjectInfo> =
        (0..NUM_OBJECTS).map(|i| make_object(&format!("obj{i}"), cats[i], appearance, &mut rng, &mut used_colours)).collect();
    let mut mug = make_object("mug", Category::Cup, appearance, &mut rng, &mut Vec::new());
    mug.half_width = 0.034 * mug.scale;
    mug.height = 0.09 * mug.scale;

    let mut x = String::with_capacity(64 * 1024);
    let _ = writeln!(x, r#"<mujoco model="fpv_kitchen">"#);
    let _ = writeln!(x, r#"<compiler angle="radian" autolimits="true"/>"#);
    // 500 Hz physics; elliptic cones with a high impratio make friction grasps hold without slip.
    let _ = writeln!(x, r#"<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"><flag multiccd="enable"/></option>"#);
    // userdata holds latched appliance states (coffee on, microwave on) so full-state replay restores them.
    let _ = writeln!(x, r#"<size nuserdata="4"/>"#);
    // Shadows and multisampling off: fast and exact RGB-D (DESIGN.md section 5).
    let _ = writeln!(
        x,
        r#"<visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/><headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/></visual>"#
    );
    let _ = writeln!(x, r#"<default>"#);
    // Collision bits: 1 = world, objects, hand; 2 = push buttons. Buttons sit flush in their
    // panels, so they only collide with the fingers (bits 1|2) and never jam against the panel.
    let _ = writeln!(x, r#"  <geom contype="1" conaffinity="1" friction="1 0.01 0.001" solref="0.004 1"/>"#);
    let _ = writeln!(x, r#"  <default class="obj"><geom density="400" friction="1.2 0.01 0.001" condim="4"/></default>"#);
    // Arm links do not collide: only the hand and fingers touch the world, which keeps the
    // scripted experts free of arm-vs-cabinet contacts (documented simplification).
    let _ = writeln!(x, r#"  <default class="arm"><geom contype="0" conaffinity="0" density="300" rgba="0.85 0.85 0.88 1"/><joint armature="0.1" damping="60"/></default>"#);
    let _ = writeln!(x, r#"  <default class="finger"><geom contype="3" conaffinity="3" friction="2 0.05 0.001" condim="4" solref="0.004 1" density="800" rgba="0.2 0.2 0.22 1"/></default>"#);
    // Visual-only geoms: no contacts and no mass (the merged box meshes sit in moving bodies too).
    let _ = writeln!(x, r#"  <default class="vis"><geom contype="0" conaffinity="0" density="0"/></default>"#);
    // Sites (handles, grips, the hand's frame) are for the experts and the reward, not for the
    // cameras: in group 3, which MuJoCo's default `mjvOption` does not draw.
    let _ = writeln!(x, r#"  <site group="{HIDDEN_GROUP}"/>"#);
    let _ = writeln!(x, r#"</default>"#);
    let _ = writeln!(x, r#"<worldbody>"#);
    // The world body's boxes, drawn as one mesh per colour at the end of the world body; the
    // `<mesh>` assets of every merged set go into one `<asset>` section after it.
    let mut world = BoxMeshes::default();
    let mut assets = MeshAssets::default();
    let _ = writeln!(x, r#"<light name="sun" directional="true" castshadow="false" pos="0 -1 3" dir="0 0.4 -1" diffuse="0.7 0.7 0.7"/>"#);
    // MuJoCo draws a plane as a grid of squares of the third size: 0.5 m squares instead of 0.1 m
    // ones are 25 times fewer triangles (0.36 ms less per control step on llvmpipe, 3 cameras at
    // 128 px); only the wrist view's floor shading changes, by up to 20 of 255 levels.
    let _ = writeln!(x, r#"<geom name="floor" type="plane" size="3 3 0.5" rgba="0.6 0.58 0.55 1"/>"#);
    wbox(&mut x, &mut world, "backwall", [-1.2, 0.65, 0.0], [1.2, 0.7, 2.2], [0.9, 0.9, 0.88]);

    // Cameras: two front agent views (left/right) looking at the workspace.
    for (name, px) in [("left_agentview", -0.75), ("right_agentview", 0.75)] {
        let pos: [f64; 3] = [px, -0.95, 1.75];
        let _ = writeln!(x, r#"<camera name="{name}" pos="{}" xyaxes="{}" fovy="55"/>"#, v3(pos), look_at(pos, [0.0, 0.3, 1.0]));
    }

    super::robot::write_robot(&mut x);

    // ---- Counter: carcass, drawer zone, top slab (with a cut-out for the sink basin).
    let sink_slot = slots.iter().position(|s| *s == SlotFixture::Sink).unwrap_or(0);
    let sx = SLOT_X[sink_slot];
    wbox(&mut x, &mut world, "counter_carcass", [-0.85, 0.02, 0.0], [0.85, 0.65, 0.60], cab_col);
    // Drawers under the two non-sink slots farthest from the robot's centre line.
    let mut dslots: Vec<usize> = (0..4).filter(|&i| i != sink_slot).collect();
    dslots.sort_by(|a, b| SLOT_X[*b].abs().partial_cmp(&SLOT_X[*a].abs()).unwrap_or(std::cmp::Ordering::Equal));
    dslots.truncate(2);
    dslots.sort();
    let mut drawers = Vec::new();
    for i in 0..4 {
        let x0 = SLOT_X[i] - 0.2;
        let x1 = SLOT_X[i] + 0.2;
        if let Some(k) = dslots.iter().position(|&d| d == i) {
            // Inner drawers are shifted outwards so the open drawer clears the robot pedestal.
            let dx = if SLOT_X[i].abs() < 0.3 { SLOT_X[i] + 0.05 * SLOT_X[i].signum() } else { SLOT_X[i] };
            let hw = 0.14;
            wbox(&mut x, &mut world, &format!("drawer{k}_fill_l"), [x0, 0.02, 0.60], [dx - hw - 0.006, 0.65, 0.86], cab_col);
            wbox(&mut x, &mut world, &format!("drawer{k}_fill_r"), [dx + hw + 0.006, 0.02, 0.60], [x1, 0.65, 0.86], cab_col);
            wbox(&mut x, &mut world, &format!("drawer{k}_back"), [dx - hw - 0.006, 0.45, 0.60], [dx + hw + 0.006, 0.65, 0.86], cab_col);
            let jn = format!("drawer{k}_slide");
            let hs = format!("drawer{k}_handle");
            let _ = writeln!(x, r#"<body name="drawer{k}" pos="{:.4} 0 0.73">"#, dx);
            let _ = writeln!(x, r#"<joint name="{jn}" type="slide" axis="0 -1 0" range="0 0.22" damping="8" frictionloss="1"/>"#);
            let mut parts = BoxMeshes::default();
            parts.add(&mut x, None, [0.0, 0.01, 0.0], [hw, 0.01, 0.105], cab_col);
            parts.add(&mut x, None, [0.0, 0.22, -0.095], [0.13, 0.2, 0.005], cab_col);
            parts.add(&mut x, None, [-0.125, 0.22, -0.04], [0.005, 0.2, 0.05], cab_col);
            parts.add(&mut x, None, [0.125, 0.22, -0.04], [0.005, 0.2, 0.05], cab_col);
            parts.add(&mut x, None, [0.0, 0.415, -0.04], [0.13, 0.005, 0.05], cab_col);
            // Handle bar near the top edge: the palm then stays above the drawer front while grasping.
            let _ = writeln!(x, r#"<geom type="capsule" fromto="-0.05 -0.05 0.075 0.05 -0.05 0.075" size="0.009" rgba="{}"/>"#, rgba(metal));
            for sxh in [-0.05, 0.05] {
                parts.add(&mut x, None, [sxh, -0.025, 0.075], [0.006, 0.025, 0.006], metal);
            }
            parts.flush(&mut x, &mut assets);
            let _ = writeln!(x, r#"<site name="{hs}" pos="0 -0.05 0.075" size="0.01"/>"#);
            let _ = writeln!(x, "</body>");
            drawers.push(Drawer {
                joint: jn,
                handle_site: hs,
                travel: 0.22,
                side_name: if k == 0 { "left" } else { "right" },
            });
        } else if i == sink_slot {
            // Around the basin (x in sx +- 0.16, y in 0.2..0.5, bottom 0.76).
            wbox(&mut x, &mut world, "sinkzone_front", [x0, 0.02, 0.60], [x1, 0.19, 0.86], cab_col);
            wbox(&mut x, &mut world, "sinkzone_back", [x0, 0.51, 0.60], [x1, 0.65, 0.86], cab_col);
            wbox(&mut x, &mut world, "sinkzone_l", [x0, 0.19, 0.60], [sx - 0.17, 0.51, 0.86], cab_col);
            wbox(&mut x, &mut world, "sinkzone_r", [sx + 0.17, 0.19, 0.60], [x1, 0.51, 0.86], cab_col);
            wbox(&mut x, &mut world, "sinkzone_under", [sx - 0.17, 0.19, 0.60], [sx + 0.17, 0.51, 0.75], cab_col);
        } else {
            wbox(&mut x, &mut world, &format!("zone{i}_fill"), [x0, 0.02, 0.60], [x1, 0.65, 0.86], cab_col);
        }
    }
    wbox(&mut x, &mut world, "counter_end_l", [-0.85, 0.02, 0.60], [-0.80, 0.65, 0.86], cab_col);
    wbox(&mut x, &mut world, "counter_end_r", [0.80, 0.02, 0.60], [0.85, 0.65, 0.86], cab_col);
    // Top slab, leaving the basin opening.
    let top_lo = COUNTER_Z - 0.04;
    wbox(&mut x, &mut world, "countertop_l", [-0.85, 0.0, top_lo], [sx - 0.16, 0.65, COUNTER_Z], top_col);
    wbox(&mut x, &mut world, "countertop_r", [sx + 0.16, 0.0, top_lo], [0.85, 0.65, COUNTER_Z], top_col);
    wbox(&mut x, &mut world, "countertop_sf", [sx - 0.16, 0.0, top_lo], [sx + 0.16, 0.2, COUNTER_Z], top_col);
    wbox(&mut x, &mut world, "countertop_sb", [sx - 0.16, 0.5, top_lo], [sx + 0.16, 0.65, COUNTER_Z], top_col);

    // ---- Sink basin, faucet handle, spout.
    let steel = [0.75, 0.77, 0.8];
    wbox(&mut x, &mut world, "basin_floor", [sx - 0.16, 0.2, 0.75], [sx + 0.16, 0.5, 0.77], steel);
    wbox(&mut x, &mut world, "basin_wall_f", [sx - 0.16, 0.2, 0.75], [sx + 0.16, 0.21, COUNTER_Z], steel);
    wbox(&mut x, &mut world, "basin_wall_b", [sx - 0.16, 0.49, 0.75], [sx + 0.16, 0.5, COUNTER_Z], steel);
    wbox(&mut x, &mut world, "basin_wall_l", [sx - 0.16, 0.2, 0.75], [sx - 0.15, 0.5, COUNTER_Z], steel);
    wbox(&mut x, &mut world, "basin_wall_r", [sx + 0.15, 0.2, 0.75], [sx + 0.16, 0.5, COUNTER_Z], steel);
    // The faucet handle sits on the side of the spout nearer the robot's centre line (reach).
    let hx = sx - 0.11 * sx.signum();
    let spout_axis = [sx, 0.53];
    let handle_axis = [hx, 0.53];
    let _ = writeln!(x, r#"<geom name="spout_base" type="cylinder" pos="{:.4} 0.53 0.93" size="0.025 0.03" rgba="{}"/>"#, sx, rgba(steel));
    let _ = writeln!(x, r#"<body name="sink_spout" pos="{:.4} 0.53 0.96">"#, sx);
    let _ = writeln!(x, r#"<joint name="sink_spout" type="hinge" axis="0 0 1" range="-1.4 1.4" damping="0.5" frictionloss="0.3"/>"#);
    let _ = writeln!(x, r#"<geom type="cylinder" pos="0 0 0.08" size="0.015 0.08" rgba="{}"/>"#, rgba(steel));
    let _ = writeln!(x, r#"<geom type="capsule" fromto="0 0 0.16 0 -0.14 0.16" size="0.013" rgba="{}"/>"#, rgba(steel));
    let _ = writeln!(x, r#"<geom type="cylinder" pos="0 -0.14 0.14" size="0.013 0.02" rgba="{}"/>"#, rgba(steel));
    let _ = writeln!(x, r#"<site name="sink_spout_grip" pos="0 -0.11 0.16" size="0.01"/>"#);
    let _ = writeln!(x, "</body>");
    let _ = writeln!(x, r#"<geom name="handle_base" type="cylinder" pos="{:.4} 0.53 0.925" size="0.02 0.025" rgba="{}"/>"#, hx, rgba(steel));
    let _ = writeln!(x, r#"<body name="sink_handle" pos="{:.4} 0.53 0.95">"#, hx);
    let _ = writeln!(x, r#"<joint name="sink_handle" type="hinge" axis="0 0 1" range="-0.1 1.2" damping="0.3" frictionloss="0.2"/>"#);
    let _ = writeln!(x, r#"<geom type="cylinder" pos="0 0 0.01" size="0.018 0.01" rgba="{}"/>"#, rgba(steel));
    let _ = writeln!(x, r#"<geom type="capsule" fromto="0 0 0.03 0 -0.1 0.03" size="0.009" rgba="{}"/>"#, rgba(metal));
    let _ = writeln!(x, r#"<site name="sink_handle_grip" pos="0 -0.08 0.03" size="0.01"/>"#);
    let _ = writeln!(x, "</body>");

    // ---- Stove: raised top, four burners, four knobs along the front edge.
    let stx = layout_x(&slots, SlotFixture::Stove);
    let stove_top = COUNTER_Z + 0.02;
    wbox(&mut x, &mut world, "stove_top", [stx - 0.19, 0.20, COUNTER_Z], [stx + 0.19, 0.62, stove_top], [0.15, 0.15, 0.16]);
    // Knob order left to right; each knob drives the burner named here.
    let burner_names = ["back left", "front left", "front right", "back right"];
    let burner_off = [[-0.09, 0.50], [-0.09, 0.34], [0.09, 0.34], [0.09, 0.50]];
    let mut burners = [[0.0; 3]; 4];
    for k in 0..4 {
        let p = [stx + burner_off[k][0], burner_off[k][1], stove_top + 0.004];
        burners[k] = p;
        let _ = writeln!(x, r#"<geom name="burner{k}" type="cylinder" pos="{}" size="0.06 0.004" rgba="0.3 0.3 0.3 1"/>"#, v3(p));
        let kx = stx - 0.135 + 0.09 * k as f64;
        let _ = writeln!(x, r#"<body name="stove_knob{k}" pos="{:.4} 0.245 {:.4}">"#, kx, stove_top);
        let _ = writeln!(x, r#"<joint name="stove_knob{k}" type="hinge" axis="0 0 1" range="-0.2 1.6" damping="0.05" frictionloss="0.08"/>"#);
        let _ = writeln!(x, r#"<geom type="cylinder" pos="0 0 0.0075" size="0.022 0.0075" rgba="0.85 0.85 0.85 1"/>"#);
        let _ = writeln!(x, r#"<geom type="box" pos="0 0 0.03" size="0.005 0.02 0.015" rgba="0.1 0.1 0.1 1"/>"#);
        let _ = writeln!(x, r#"<site name="stove_knob{k}_grip" pos="0 0 0.03" size="0.006"/>"#);
        let _ = writeln!(x, "</body>");
    }
    let stove = Stove {
        burners,
        burner_names,
        top: Aabb { lo: [stx - 0.19, 0.27, stove_top - 0.01], hi: [stx + 0.19, 0.62, stove_top + 0.12] },
    };

    // ---- Microwave: chamber on the outer side with the hinge at the outer edge, so the open door
    // swings away from the robot's centre line; control panel with start/stop on the inner side.
    let mx = layout_x(&slots, SlotFixture::Microwave);
    let m = if mx < 0.0 { 1.0 } else { -1.0 };
    let ux = |u0: f64, u1: f64| -> (f64, f64) {
        let (a, b) = (mx + m * u0, mx + m * u1);
        (a.min(b), a.max(b))
    };
    let mw = [0.25, 0.25, 0.27];
    let (fx0, fx1) = ux(-0.2, 0.2);
    wbox(&mut x, &mut world, "mw_floor", [fx0, 0.26, COUNTER_Z], [fx1, 0.6, COUNTER_Z + 0.02], mw);
    wbox(&mut x, &mut world, "mw_roof", [fx0, 0.26, 1.18], [fx1, 0.6, 1.2], mw);
    wbox(&mut x, &mut world, "mw_back", [fx0, 0.58, COUNTER_Z], [fx1, 0.6, 1.2], mw);
    let (a, b) = ux(-0.2, -0.19);
    wbox(&mut x, &mut world, "mw_outer", [a, 0.26, COUNTER_Z], [b, 0.6, 1.2], mw);
    let (a, b) = ux(0.07, 0.2);
    wbox(&mut x, &mut world, "mw_panel", [a, 0.26, COUNTER_Z], [b, 0.6, 1.2], [0.12, 0.12, 0.13]);
    let hinge_x = mx + m * -0.195;
    // The door's bottom edge stays above a neighbouring stove top when it swings open.
    let axis = if m > 0.0 { "0 0 -1" } else { "0 0 1" };
    let _ = writeln!(x, r#"<body name="microwave_door" pos="{:.4} 0.26 1.05">"#, hinge_x);
    let _ = writeln!(x, r#"<joint name="microwave_door" type="hinge" axis="{axis}" range="0 1.9" damping="0.5" frictionloss="1.0"/>"#);
    let _ = writeln!(x, r#"<geom type="box" pos="{:.4} -0.011 0.01" size="0.1325 0.01 0.135" rgba="0.1 0.1 0.1 0.6"/>"#, m * 0.1325);
    let _ = writeln!(x, r#"<geom type="capsule" fromto="{hx:.4} -0.055 -0.1 {hx:.4} -0.055 0.1" size="0.008" rgba="{}"/>"#, rgba(metal), hx = m * 0.24);
    let mut parts = BoxMeshes::default();
    parts.add(&mut x, None, [m * 0.24, -0.035, 0.09], [0.005, 0.02, 0.005], metal);
    parts.add(&mut x, None, [m * 0.24, -0.035, -0.09], [0.005, 0.02, 0.005], metal);
    parts.flush(&mut x, &mut assets);
    let _ = writeln!(x, r#"<site name="microwave_door_handle" pos="{:.4} -0.055 0" size="0.01"/>"#, m * 0.24);
    let _ = writeln!(x, "</body>");
    for (k, (nm, col)) in [("microwave_start", [0.1, 0.7, 0.2]), ("microwave_stop", [0.8, 0.1, 0.1])].iter().enumerate() {
        let bx = mx + m * (0.12 + 0.05 * k as f64);
        let _ = writeln!(x, r#"<body name="{nm}" pos="{:.4} 0.2525 1.08">"#, bx);
        // Spring-loaded push button: travel 1 cm into the panel.
        let _ = writeln!(x, r#"<joint name="{nm}" type="slide" axis="0 1 0" range="0 0.01" stiffness="300" springref="-0.005" damping="2"/>"#);
        let _ = writeln!(x, r#"<geom type="box" size="0.012 0.0075 0.012" rgba="{}" contype="2" conaffinity="2"/>"#, rgba(*col));
        let _ = writeln!(x, r#"<site name="{nm}_btn" pos="0 -0.0075 0" size="0.005"/>"#);
        let _ = writeln!(x, "</body>");
    }
    let (ix0, ix1) = ux(-0.19, 0.07);
    let microwave = Microwave {
        interior: Aabb { lo: [ix0, 0.27, COUNTER_Z + 0.01], hi: [ix1, 0.58, 1.18] },
        door: Door {
            joint: "microwave_door".into(),
            handle_site: "microwave_door_handle".into(),
            hinge_xy: [hinge_x, 0.26],
            side: m,
            range: 1.9,
        },
    };

    // ---- Coffee machine: body at the back, overhang with spout, holder plate, top button.
    let cx = layout_x(&slots, SlotFixture::Coffee);
    let cm = [0.2, 0.2, 0.22];
    wbox(&mut x, &mut world, "coffee_body", [cx - 0.11, 0.40, COUNTER_Z], [cx + 0.11, 0.62, 1.28], cm);
    wbox(&mut x, &mut world, "coffee_overhang", [cx - 0.11, 0.32, 1.18], [cx + 0.11, 0.40, 1.28], cm);
    let _ = writeln!(x, r#"<geom name="coffee_spout" class="vis" type="cylinder" pos="{:.4} 0.35 1.165" size="0.012 0.015" rgba="0.1 0.1 0.1 1"/>"#, cx);
    let holder_top = [cx, 0.33, COUNTER_Z + 0.01];
    let _ = writeln!(x, r#"<geom name="coffee_holder" type="cylinder" pos="{:.4} 0.33 {:.4}" size="0.05 0.005" rgba="0.1 0.1 0.1 1"/>"#, cx, COUNTER_Z + 0.005);
    let _ = writeln!(x, r#"<site name="coffee_holder" pos="{}" size="0.01"/>"#, v3(holder_top));
    // The button faces the robot on the overhang front: the wall cabinet above leaves no room
    // to press from the top.
    let _ = writeln!(x, r#"<body name="coffee_button" pos="{:.4} 0.3125 1.23">"#, cx);
    let _ = writeln!(x, r#"<joint name="coffee_button" type="slide" axis="0 1 0" range="0 0.01" stiffness="300" springref="-0.005" damping="2"/>"#);
    let _ = writeln!(x, r#"<geom type="box" size="0.014 0.0075 0.014" rgba="0.9 0.6 0.1 1" contype="2" conaffinity="2"/>"#);
    let _ = writeln!(x, r#"<site name="coffee_button_btn" pos="0 -0.0075 0" size="0.005"/>"#);
    let _ = writeln!(x, "</body>");

    // ---- Wall cabinets above the counter back.
    let sgn = if mirror { -1.0 } else { 1.0 };
    let single_cx = -0.22 * sgn;
    let double_cx = 0.32 * sgn;
    let (z0, z1, y0, y1) = (1.32, 1.68, 0.33, 0.63);
    let cab = |x: &mut String, world: &mut BoxMeshes, assets: &mut MeshAssets, name: &str, cxx: f64, w: f64, doors: &[(f64, f64)]| -> Cabinet {
        let (xl, xr) = (cxx - w / 2.0, cxx + w / 2.0);
        wbox(x, world, &format!("{name}_bottom"), [xl, y0, z0], [xr, y1, z0 + 0.02], cab_col);
        wbox(x, world, &format!("{name}_top"), [xl, y0, z1 - 0.02], [xr, y1, z1], cab_col);
        wbox(x, world, &format!("{name}_left"), [xl, y0, z0], [xl + 0.02, y1, z1], cab_col);
        wbox(x, world, &format!("{name}_right"), [xr - 0.02, y0, z0], [xr, y1, z1], cab_col);
        wbox(x, world, &format!("{name}_back"), [xl, y1 - 0.02, z0], [xr, y1, z1], cab_col);
        let mut ds = Vec::new();
        for (k, &(hx, side)) in doors.iter().enumerate() {
            let dw = if doors.len() == 1 { w - 0.01 } else { w / 2.0 - 0.008 };
            let jn = format!("{name}_door{k}");
            let hs = format!("{name}_door{k}_handle");
            let _ = writeln!(x, r#"<body name="{jn}" pos="{:.4} {:.4} {:.4}">"#, hx, y0 - 0.002, (z0 + z1) / 2.0);
            // Opening rotates the free edge towards the robot (-y) for either hinge side.
            let axis = if side > 0.0 { "0 0 -1" } else { "0 0 1" };
            let _ = writeln!(x, r#"<joint name="{jn}" type="hinge" axis="{axis}" range="0 1.6" damping="0.6" frictionloss="1.0"/>"#);
            let _ = writeln!(x, r#"<geom type="box" pos="{:.4} -0.01 0" size="{:.4} 0.01 0.175" rgba="{}"/>"#, side * dw / 2.0, dw / 2.0, rgba(cab_col));
            let hxl = side * (dw - 0.06);
            let _ = writeln!(x, r#"<geom type="capsule" fromto="{:.4} -0.07 -0.12 {:.4} -0.07 -0.12" size="0.009" rgba="{}"/>"#, hxl - 0.04, hxl + 0.04, rgba(metal));
            let mut parts = BoxMeshes::default();
            for o in [-0.035, 0.035] {
                parts.add(x, None, [hxl + o, -0.045, -0.12], [0.006, 0.025, 0.006], metal);
            }
            parts.flush(x, assets);
            let _ = writeln!(x, r#"<site name="{hs}" pos="{:.4} -0.07 -0.12" size="0.01"/>"#, hxl);
            let _ = writeln!(x, "</body>");
            ds.push(Door { joint: jn, handle_site: hs, hinge_xy: [hx, y0 - 0.002], side, range: 1.6 });
        }
        Cabinet { interior: Aabb { lo: [xl + 0.02, y0, z0 + 0.02], hi: [xr - 0.02, y1 - 0.02, z1 - 0.02] }, doors: ds }
    };
    let sw = 0.36;
    let single_doors = if single_left_hinge {
        vec![(single_cx - sw / 2.0 + 0.004, 1.0)]
    } else {
        vec![(single_cx + sw / 2.0 - 0.004, -1.0)]
    };
    let single_cab = cab(&mut x, &mut world, &mut assets, "single_cab", single_cx, sw, &single_doors);
    let dw = 0.56;
    let double_cab = cab(&mut x, &mut world, &mut assets, "double_cab", double_cx, dw, &[(double_cx - dw / 2.0 + 0.004, 1.0), (double_cx + dw / 2.0 - 0.004, -1.0)]);

    // ---- Objects (free bodies); the task places them at reset, so here they start parked.
    for (i, o) in objects.iter().chain(std::iter::once(&mug)).enumerate() {
        let park = [-0.7 + 0.12 * i as f64, 0.1, COUNTER_Z + 0.002];
        let _ = writeln!(x, r#"<body name="{}" pos="{}">"#, o.name, v3(park));
        let _ = writeln!(x, r#"<freejoint name="{}_joint"/>"#, o.name);
        if o.name == "mug" {
            let r = 0.034 * o.scale;
            let h = 0.09 * o.scale;
            let _ = writeln!(x, r#"<geom class="obj" type="cylinder" size="{:.4} {:.4}" pos="0 0 {:.4}" rgba="{}"/>"#, r, h / 2.0, h / 2.0, rgba(o.rgb));
            // Handle on +y so a grasp with the fingers along x never touches it.
            let _ = writeln!(x, r#"<geom class="obj" type="box" size="0.006 0.012 0.028" pos="0 {:.4} {:.4}" rgba="{}"/>"#, r + 0.012, h * 0.55, rgba(o.rgb));
        } else {
            object_geoms(&mut x, &o.name, o.category, o.scale, o.rgb);
        }
        let _ = writeln!(x, "</body>");
    }
    world.flush(&mut x, &mut assets);
    let _ = writeln!(x, "</worldbody>");
    let _ = writeln!(x, "<asset>\n{}</asset>", assets.xml);
    super::robot::write_actuators(&mut x);
    let _ = writeln!(x, "</mujoco>");

    let layout = Layout {
        style,
        slots,
        scheme,
        counter: Aabb { lo: [-0.8, 0.01, COUNTER_Z - 0.01], hi: [0.8, 0.21, COUNTER_Z + 0.1] },
        single_cab,
        double_cab,
        drawers,
        sink: Sink {
            basin: Aabb { lo: [sx - 0.15, 0.21, 0.76], hi: [sx + 0.15, 0.49, COUNTER_Z + 0.05] },
            handle_axis,
            spout_axis,
        },
        stove,
        microwave,
        coffee: Coffee { holder_top },
        objects,
        mug,
    };
    Kitchen { mjcf: x, layout }
}

fn layout_x(slots: &[SlotFixture; 4], f: SlotFixture) -> f64 {
    SLOT_X[slots.iter().position(|s| *s == f).unwrap_or(0)]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::camera::{CameraConfig, Cameras};
    use mujoco_rs::prelude::*;

    /// A scene of touching boxes in two colours (a cabinet-like shell and its handle blocks) in
    /// the world and in a hinged body, written either as plain box geoms or through
    /// [`BoxMeshes`], seen by two cameras.
    fn shell_scene(merged: bool) -> String {
        let cab = [0.6, 0.55, 0.4];
        let metal = [0.7, 0.7, 0.75];
        let boxes: [([f64; 3], [f64; 3], [f64; 3]); 5] = [
            ([-0.3, 0.0, 0.0], [-0.28, 0.3, 0.5], cab),
            ([0.28, 0.0, 0.0], [0.3, 0.3, 0.5], cab),
            ([-0.3, 0.0, 0.48], [0.3, 0.3, 0.5], cab),
            ([-0.3, 0.28, 0.0], [0.3, 0.3, 0.5], cab),
            ([-0.05, -0.05, 0.42], [0.05, 0.0, 0.45], metal),
        ];
        let mut x = String::from(
            r#"<mujoco><statistic extent="2" center="0 0 0.3"/><visual><global offwidth="128" offheight="128"/><quality offsamples="0" shadowsize="0"/></visual>
<default><default class="vis"><geom contype="0" conaffinity="0" density="0"/></default></default><worldbody>
<light directional="true" castshadow="false" pos="0 -1 3" dir="0 0.4 -1"/>
"#,
        );
        for (name, pos) in [("front", [0.25, -0.75, 0.7]), ("side", [-0.65, -0.45, 0.65])] {
            let _ = writeln!(x, r#"<camera name="{name}" pos="{}" xyaxes="{}" fovy="55"/>"#, v3(pos), look_at(pos, [0.0, 0.15, 0.25]));
        }
        let (mut world, mut assets) = (BoxMeshes::default(), MeshAssets::default());
        for (k, (lo, hi, col)) in boxes.into_iter().enumerate() {
            if merged {
                wbox(&mut x, &mut world, &format!("b{k}"), lo, hi, col);
            } else {
                let (c, h) = centre_half(lo, hi);
                let _ = writeln!(x, r#"<geom type="box" pos="{}" size="{}" rgba="{}"/>"#, v3(c), v3(h), rgba(col));
            }
        }
        // A door in a body of its own, opened 0.5 rad, with two blocks of one colour.
        let _ = writeln!(x, r#"<body name="door" pos="-0.3 -0.01 0.25" euler="0 0 -0.5"><joint type="hinge" axis="0 0 1"/>"#);
        let mut door = BoxMeshes::default();
        for (p, s, col) in [([0.3, 0.0, 0.0], [0.3, 0.01, 0.25], cab), ([0.5, -0.03, 0.1], [0.01, 0.02, 0.06], metal), ([0.5, -0.03, -0.1], [0.01, 0.02, 0.06], metal)] {
            if merged {
                door.add(&mut x, None, p, s, col);
            } else {
                let _ = writeln!(x, r#"<geom type="box" pos="{}" size="{}" rgba="{}"/>"#, v3(p), v3(s), rgba(col));
            }
        }
        door.flush(&mut x, &mut assets);
        x.push_str("</body>\n");
        world.flush(&mut x, &mut assets);
        let _ = write!(x, "</worldbody><asset>{}</asset></mujoco>", assets.xml);
        x
    }

    fn render(xml: &str) -> (MjModel, Vec<crate::sim::camera::CameraImage>) {
        let model = MjModel::from_xml_string(xml).unwrap();
        let mut data = MjData::new(&model);
        data.forward();
        let cfg = CameraConfig { names: vec!["front".into(), "side".into()], width: 96, height: 96, ..Default::default() };
        let views = Cameras::new(&model, &cfg).unwrap().render(&mut data).unwrap();
        drop(data);
        (model, views)
    }

    #[test]
    fn merged_box_meshes_render_like_the_boxes_and_weigh_nothing() {
        let (plain_model, plain) = render(&shell_scene(false));
        let (merged_model, merged) = render(&shell_scene(true));
        // 5 world boxes in 2 colours -> 2 meshes; the door's 3 boxes in 2 colours -> 2 meshes.
        assert_eq!(merged_model.ffi().nmesh, 4);
        let groups = merged_model.geom_group();
        let drawn = groups.iter().filter(|&&g| g < 3).count();
        assert_eq!((plain_model.ffi().ngeom, drawn), (8, 4), "every box hidden, one drawn mesh per body and colour");
        assert!(groups.iter().filter(|&&g| g == HIDDEN_GROUP as i32).count() == 8);
        // The visual meshes add no mass: the door weighs what its three boxes do.
        let door = plain_model.name_to_id(MjtObjBase::mjOBJ_BODY, "door").unwrap();
        let (a, b) = (plain_model.body_mass()[door], merged_model.body_mass()[door]);
        assert!((a - b).abs() < 1e-9 * a, "door mass {a} (boxes) vs {b} (boxes + meshes)");
        for (p, m) in plain.iter().zip(&merged) {
            // The same surfaces at the same depths (the statistic is fixed, so near/far agree)...
            let (far, n) = (p.far, p.depth.len());
            let hit = p.depth.iter().filter(|&&d| d < 0.99 * far).count();
            assert!(hit > n / 4, "{}: the boxes fill {hit} of {n} pixels", p.name);
            let off = p.depth.iter().zip(&m.depth).filter(|(a, b)| (*a - *b).abs() > 1e-3).count();
            assert!(off <= n / 200, "{}: {off} of {n} depth pixels differ by > 1 mm", p.name);
            // ... in the same colours, up to the odd edge pixel.
            let diff: Vec<i32> = p.rgb.iter().zip(&m.rgb).map(|(&a, &b)| (a as i32 - b as i32).abs()).collect();
            let mean = diff.iter().sum::<i32>() as f64 / diff.len() as f64;
            let big = diff.chunks(3).filter(|c| c.iter().any(|&d| d > 12)).count();
            assert!(mean < 1.0 && big <= n / 100, "{}: mean |rgb diff| {mean:.3}, {big} of {n} pixels off by > 12", p.name);
        }
    }

    #[test]
    fn the_kitchens_visual_meshes_change_neither_mass_nor_motion() {
        for (seed, split) in [(0, Split::Train), (7, Split::Eval)] {
            let full = generate(seed, split).mjcf;
            assert!(full.contains(r#"class="vis" type="mesh""#) && full.contains(r#"<site group="3"/>"#));
            // The same kitchen without its merged meshes: only the (hidden) collision boxes.
            let bare: String = full.lines().filter(|l| !l.contains(r#"class="vis" type="mesh""#)).map(|l| format!("{l}\n")).collect();
            let (a, b) = (MjModel::from_xml_string(&full).unwrap(), MjModel::from_xml_string(&bare).unwrap());
            assert_eq!(a.body_mass(), b.body_mass());
            assert_eq!(a.body_inertia(), b.body_inertia());
            // Every collision box is hidden from the cameras and drawn by a mesh instead.
            let hidden = a.geom_group().iter().filter(|&&g| g == HIDDEN_GROUP as i32).count();
            let mesh_boxes: usize = (0..a.ffi().nmesh as usize).map(|m| a.mesh_vertnum()[m] as usize / 24).sum();
            assert!(hidden > 40 && hidden == mesh_boxes, "{hidden} hidden boxes, {mesh_boxes} boxes in meshes");
            let (mut da, mut db) = (MjData::new(&a), MjData::new(&b));
            for t in 0..300 {
                for (k, (ca, cb)) in da.ctrl_mut().iter_mut().zip(db.ctrl_mut().iter_mut()).enumerate() {
                    *ca = 0.3 * ((t as f64) * 0.02 + k as f64).sin();
                    *cb = *ca;
                }
                da.step();
                db.step();
            }
            assert_eq!(da.qpos(), db.qpos(), "seed {seed}: the meshes changed the motion");
        }
    }
}
