//! Simulator observation throughput: control steps per second with the three cameras rendered,
//! depth fused into a base-frame point cloud and FPS-downsampled to 4096 points (issue 4 item 9,
//! target >= 100 steps/s at 128x128 on one core).
//!
//! One core: MuJoCo and the fusion are single-threaded, and llvmpipe rasterises in the calling
//! thread with `LP_NUM_THREADS=0` (set unless the caller sets it). Besides criterion's own
//! (wall-clock) report, the bench prints a markdown table of per-stage medians over 200
//! individually timed steps, both wall-clock and on-CPU time of the thread
//! (`CLOCK_THREAD_CPUTIME_ID`): on a shared machine the CPU time is the number that does not
//! depend on what else runs.
//! `FPV_BENCH_TASK` picks the task (default OpenDrawer), `FPV_BENCH_SIZE` the image size.

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use fpvnet::sim::camera::{body_pose, CameraConfig};
use fpvnet::sim::pointcloud::{downsample, downsample_presampled, fuse, voxel_presample, Observer, PointCloudConfig, KITCHEN_WORKSPACE, PRESAMPLE};
use fpvnet::sim::{Env, Expert, Split};
use fpvnet::testutil::median;

fn task() -> String {
    std::env::var("FPV_BENCH_TASK").unwrap_or_else(|_| "OpenDrawer".into())
}

fn size() -> usize {
    std::env::var("FPV_BENCH_SIZE").ok().and_then(|s| s.parse().ok()).unwrap_or(128)
}

/// An env with its expert and observer, reset to the start state when an episode ends so the
/// measured steps are always mid-task.
struct Rig {
    env: Env,
    expert: Expert,
    observer: Observer,
    start: Vec<f64>,
}

impl Rig {
    fn new() -> Rig {
        let env = Env::new(&task(), 0, Split::Train).expect("bench task");
        let observer = Observer::new(env.model(), &CameraConfig::square(size()), &PointCloudConfig { crop: Some(KITCHEN_WORKSPACE), ..Default::default() })
            .expect("headless renderer (needs libegl1, libegl-mesa0, libgl1-mesa-dri)");
        let expert = Expert::new(&env, 0);
        let start = env.state();
        Rig { env, expert, observer, start }
    }

    /// One full control step: observe (3 renders, fusion, FPS), expert action, 25 physics substeps.
    fn step(&mut self) -> usize {
        let obs = self.observer.observe(self.env.data_mut()).expect("render");
        let a = self.expert.action(&self.env);
        if self.env.step(&a).done {
            self.env.set_state(&self.start).expect("reset");
            self.expert = Expert::new(&self.env, 0);
        }
        obs.point_cloud.len()
    }
}

#[repr(C)]
struct Timespec {
    sec: i64,
    nsec: i64,
}

extern "C" {
    // From the C library every Rust binary on Linux links; no extra crate needed.
    fn clock_gettime(clock: i32, ts: *mut Timespec) -> i32;
}

/// Nanoseconds this thread has run on a CPU (`CLOCK_THREAD_CPUTIME_ID`); 0 where unavailable.
fn cpu_ns() -> u64 {
    const CLOCK_THREAD_CPUTIME_ID: i32 = 3;
    let mut ts = Timespec { sec: 0, nsec: 0 };
    // SAFETY: `ts` is a valid, writable timespec (two 64-bit fields on x86_64/aarch64 Linux).
    let rc = unsafe { clock_gettime(CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    ts.sec as u64 * 1_000_000_000 + ts.nsec as u64
}

/// A point in time on both clocks.
#[derive(Clone, Copy)]
struct Stamp(Instant, u64);

impl Stamp {
    fn now() -> Stamp {
        Stamp(Instant::now(), cpu_ns())
    }
    /// (wall, cpu) seconds since `earlier`.
    fn since(&self, earlier: &Stamp) -> (f64, f64) {
        ((self.0 - earlier.0).as_secs_f64(), self.1.saturating_sub(earlier.1) as f64 * 1e-9)
    }
}

/// Times each stage separately over `n` steps and prints medians as a markdown table.
fn table(rig: &mut Rig, n: usize) {
    // Per stage: (wall, cpu) samples.
    let mut st: Vec<(Vec<f64>, Vec<f64>)> = vec![(vec![], vec![]); 6];
    let mut fused_pts = vec![];
    let mut cand_pts = vec![];
    for _ in 0..n {
        let t0 = Stamp::now();
        let views = rig.observer.cameras.render(rig.env.data_mut()).expect("render");
        let t1 = Stamp::now();
        let base = body_pose(rig.env.data(), "robot0_base").expect("robot0_base");
        let fused = fuse(&views, &base, Some(&KITCHEN_WORKSPACE));
        let t2 = Stamp::now();
        // What the observer stores: the voxel pre-filter, then FPS on the candidates.
        let pc = downsample_presampled(&fused, 4096, PRESAMPLE);
        let t3 = Stamp::now();
        let a = rig.expert.action(&rig.env);
        if rig.env.step(&a).done {
            rig.env.set_state(&rig.start).expect("reset");
            rig.expert = Expert::new(&rig.env, 0);
        }
        let t4 = Stamp::now();
        // For comparison only, outside the step total: FPS over every cropped point.
        let exact = downsample(&fused, 4096);
        let t5 = Stamp::now();
        std::hint::black_box((pc, exact));
        fused_pts.push(fused.len() as f64);
        let xyz: Vec<[f32; 3]> = fused.iter().map(|p| [p[0], p[1], p[2]]).collect();
        cand_pts.push(voxel_presample(&xyz, 4096, PRESAMPLE).len() as f64);
        for (k, (a, b)) in [(t0, t1), (t1, t2), (t2, t3), (t3, t4), (t0, t4), (t4, t5)].iter().enumerate() {
            let (w, c) = b.since(a);
            st[k].0.push(w);
            st[k].1.push(c);
        }
    }
    let row = |k: usize| (median(st[k].0.clone()) * 1e3, median(st[k].1.clone()) * 1e3);
    println!();
    println!(
        "| sim stage ({} {}x{}, LP_NUM_THREADS={}, {} steps) | median wall ms | median CPU ms |",
        task(),
        size(),
        size(),
        std::env::var("LP_NUM_THREADS").unwrap_or_default(),
        n
    );
    println!("| --- | --- | --- |");
    let names = [
        "render 3 cameras (RGB + depth)".to_string(),
        format!("fuse to base frame + workspace crop ({:.0} points)", median(fused_pts)),
        format!("voxel pre-filter ({:.0} candidates) + FPS to 4096", median(cand_pts)),
        "expert + controller + 25 physics substeps".to_string(),
    ];
    for (k, name) in names.iter().enumerate() {
        let (w, c) = row(k);
        println!("| {name} | {w:.2} | {c:.2} |");
    }
    let (w, c) = row(4);
    println!("| **control step total** | **{w:.2}** ({:.0} steps/s) | **{c:.2}** ({:.0} steps/s) |", 1e3 / w, 1e3 / c);
    let (w, c) = row(5);
    println!("| (not in the step: FPS to 4096 over every cropped point, `presample = 0`) | {w:.2} | {c:.2} |");
    println!();
}

fn bench(c: &mut Criterion) {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // Before the first GL context: llvmpipe reads it at start-up.
        std::env::set_var("LP_NUM_THREADS", "0");
    }
    let mut rig = Rig::new();
    for _ in 0..10 {
        rig.step();
    }
    table(&mut rig, 200);
    let mut g = c.benchmark_group("sim");
    g.bench_function(format!("control_step_3cams_{}_fps4096", size()), |b| b.iter(|| rig.step()));
    g.bench_function("render_3cams", |b| b.iter(|| rig.observer.cameras.render(rig.env.data_mut()).unwrap()));
    g.finish();
}

criterion_group!(
    name = benches;
    config = Criterion::default().sample_size(20).warm_up_time(std::time::Duration::from_millis(500)).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
);
criterion_main!(benches);
