//! Simulator observation throughput: control steps per second with the three cameras rendered,
//! depth fused into a base-frame point cloud and FPS-downsampled to 4096 points (issue 4 item 9,
//! target >= 100 steps/s at 128x128 on one core).
//!
//! One core: MuJoCo and the fusion are single-threaded, and llvmpipe's rasteriser threads are
//! limited with `LP_NUM_THREADS=1` unless the caller sets it. Besides criterion's own report, the
//! bench prints a markdown table of medians over individually timed steps for BENCHMARKS.md.
//! `FPV_BENCH_TASK` picks the task (default OpenDrawer), `FPV_BENCH_SIZE` the image size.

use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use fpvnet::sim::camera::{body_pose, CameraConfig};
use fpvnet::sim::pointcloud::{downsample, fuse, Observer, PointCloudConfig};
use fpvnet::sim::{Env, Expert, Split};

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
        let observer = Observer::new(env.model(), &CameraConfig::square(size()), &PointCloudConfig::default())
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Times each stage separately over `n` steps and prints medians as a markdown table.
fn table(rig: &mut Rig, n: usize) {
    let (mut t_render, mut t_fuse, mut t_fps, mut t_phys, mut t_total) = (vec![], vec![], vec![], vec![], vec![]);
    let mut fused_pts = vec![];
    for _ in 0..n {
        let t0 = Instant::now();
        let views = rig.observer.cameras.render(rig.env.data_mut()).expect("render");
        let t1 = Instant::now();
        let base = body_pose(rig.env.data(), "robot0_base").expect("robot0_base");
        let fused = fuse(&views, &base, None);
        let t2 = Instant::now();
        let pc = downsample(&fused, 4096);
        let t3 = Instant::now();
        let a = rig.expert.action(&rig.env);
        if rig.env.step(&a).done {
            rig.env.set_state(&rig.start).expect("reset");
            rig.expert = Expert::new(&rig.env, 0);
        }
        let t4 = Instant::now();
        std::hint::black_box(pc);
        fused_pts.push(fused.len() as f64);
        t_render.push((t1 - t0).as_secs_f64());
        t_fuse.push((t2 - t1).as_secs_f64());
        t_fps.push((t3 - t2).as_secs_f64());
        t_phys.push((t4 - t3).as_secs_f64());
        t_total.push((t4 - t0).as_secs_f64());
    }
    let ms = |v: &Vec<f64>| median(v.clone()) * 1e3;
    let total = ms(&t_total);
    println!();
    println!("| sim stage ({} {}x{}, LP_NUM_THREADS={}) | median ms / step |", task(), size(), size(), std::env::var("LP_NUM_THREADS").unwrap_or_default());
    println!("| --- | --- |");
    println!("| render 3 cameras (RGB + depth) | {:.2} |", ms(&t_render));
    println!("| fuse to base frame ({:.0} points) | {:.2} |", median(fused_pts), ms(&t_fuse));
    println!("| FPS to 4096 | {:.2} |", ms(&t_fps));
    println!("| expert + controller + 25 physics substeps | {:.2} |", ms(&t_phys));
    println!("| **control step total** | **{total:.2}** ({:.0} steps/s) |", 1e3 / total);
    println!();
}

fn bench(c: &mut Criterion) {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // Before the first GL context: llvmpipe reads it at start-up.
        std::env::set_var("LP_NUM_THREADS", "1");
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
