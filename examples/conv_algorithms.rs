//! Times the CPU conv2d forward by each algorithm (Winograd F(2x2,3x3), im2col + GEMM, and the
//! dense GEMM of whole-map convs where the map allows) at ResNet-18's 3x3 stage shapes, for the
//! batch sizes given (default 1 2 4 8 32): the measurement behind `backend::cpu::conv2d::algorithm`'s
//! rule. Best of 7 rounds of 3 calls each, alternated.
//!
//! ```sh
//! RAYON_NUM_THREADS=1 MATMUL_NUM_THREADS=1 cargo run --release --example conv_algorithms -- 1 8
//! ```

use fpvnet::backend::cpu::conv2d::{algorithm, conv2d_using, is_whole_map, Algorithm};
use fpvnet::backend::desc::Conv2dGeom;
use std::time::Instant;

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("batch sizes are positive integers")).collect();
    let batches = if args.is_empty() { vec![1, 2, 4, 8, 32] } else { args };
    println!("| batch | channels | map | Winograd ms | im2col ms | whole map ms | Winograd / im2col | picked |");
    println!("| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |");
    for &b in &batches {
        // The tiny config's stages (width 16 at 64 px) and fpv_mlp's (width 64 at 128 px).
        for (c, s) in [(16usize, 16usize), (32, 8), (64, 4), (128, 2), (64, 32), (128, 16), (256, 8), (512, 4)] {
            let g = Conv2dGeom::new([b, c, s, s], [c, c, 3, 3], 1, 1).expect("valid geometry");
            let x = fpvnet::testutil::rand_vec(b * c * s * s, 1, -1.0, 1.0);
            let w = fpvnet::testutil::rand_vec(c * c * 9, 2, -0.1, 0.1);
            let mut best = [f64::MAX; 3];
            let algs: &[Algorithm] = if is_whole_map(&g) { &[Algorithm::Winograd, Algorithm::Im2col, Algorithm::WholeMap] } else { &[Algorithm::Winograd, Algorithm::Im2col] };
            for _ in 0..7 {
                for (i, &alg) in algs.iter().enumerate() {
                    let t = Instant::now();
                    for _ in 0..3 {
                        std::hint::black_box(conv2d_using(alg, &x, &w, None, &g));
                    }
                    best[i] = best[i].min(t.elapsed().as_secs_f64() * 1e3 / 3.0);
                }
            }
            let whole = if is_whole_map(&g) { format!("{:.3}", best[2]) } else { "-".to_string() };
            println!("| {b} | {c} | {s}x{s} | {:.3} | {:.3} | {whole} | {:.2} | {:?} |", best[0], best[1], best[0] / best[1], algorithm(&g));
        }
    }
}
