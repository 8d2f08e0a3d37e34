//! Times the CPU conv2d forward, input gradient and weight gradient at every conv of one view's
//! FilmResNet-18 in a training step: the tiny config (width 16, 64 px, batch 32) by default,
//! fpv_mlp (width 64, 128 px, batch 8) with `paper`. Best of 5 calls each; the totals count every
//! conv of the three views. Behind `one_gemm_weight_gradient`'s rule (BENCHMARKS.md, session 14).
//!
//! ```sh
//! cargo run --release --example conv_shapes [-- paper]
//! ```

use fpvnet::backend::cpu::conv2d::{conv2d, conv2d_backward_input, conv2d_backward_weight};
use fpvnet::backend::desc::Conv2dGeom;
use std::time::Instant;
fn main() {
    let big = match std::env::args().nth(1).as_deref() {
        None => false,
        Some("paper") => true,
        Some(a) => panic!("unknown argument {a:?}: expected nothing (tiny) or `paper`"),
    };
    let b = if big { 8 } else { 32 };
    let shapes: Vec<(&str, [usize; 4], [usize; 4], usize, usize, usize)> = if big { vec![
        ("stem", [b, 3, 128, 128], [64, 3, 7, 7], 2, 3, 1),
        ("l1", [b, 64, 32, 32], [64, 64, 3, 3], 1, 1, 4),
        ("l2a", [b, 64, 32, 32], [128, 64, 3, 3], 2, 1, 1),
        ("l2d", [b, 64, 32, 32], [128, 64, 1, 1], 2, 0, 1),
        ("l2", [b, 128, 16, 16], [128, 128, 3, 3], 1, 1, 3),
        ("l3a", [b, 128, 16, 16], [256, 128, 3, 3], 2, 1, 1),
        ("l3d", [b, 128, 16, 16], [256, 128, 1, 1], 2, 0, 1),
        ("l3", [b, 256, 8, 8], [256, 256, 3, 3], 1, 1, 3),
        ("l4a", [b, 256, 8, 8], [512, 256, 3, 3], 2, 1, 1),
        ("l4d", [b, 256, 8, 8], [512, 256, 1, 1], 2, 0, 1),
        ("l4", [b, 512, 4, 4], [512, 512, 3, 3], 1, 1, 3),
    ] } else { vec![
        ("stem", [b, 3, 64, 64], [16, 3, 7, 7], 2, 3, 1),
        ("l1", [b, 16, 16, 16], [16, 16, 3, 3], 1, 1, 4),
        ("l2a", [b, 16, 16, 16], [32, 16, 3, 3], 2, 1, 1),
        ("l2d", [b, 16, 16, 16], [32, 16, 1, 1], 2, 0, 1),
        ("l2", [b, 32, 8, 8], [32, 32, 3, 3], 1, 1, 3),
        ("l3a", [b, 32, 8, 8], [64, 32, 3, 3], 2, 1, 1),
        ("l3d", [b, 32, 8, 8], [64, 32, 1, 1], 2, 0, 1),
        ("l3", [b, 64, 4, 4], [64, 64, 3, 3], 1, 1, 3),
        ("l4a", [b, 64, 4, 4], [128, 64, 3, 3], 2, 1, 1),
        ("l4d", [b, 64, 4, 4], [128, 64, 1, 1], 2, 0, 1),
        ("l4", [b, 128, 2, 2], [128, 128, 3, 3], 1, 1, 3),
    ] };
    let mut tot = [0.0; 3];
    println!("| conv | count | fwd ms | dx ms | dw ms | GFLOP/s fwd | dx | dw |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |");
    for (name, xs, ws, s, p, count) in shapes {
        let g = Conv2dGeom::new(xs, ws, s, p).unwrap();
        let x = fpvnet::testutil::rand_vec(xs.iter().product(), 1, -1.0, 1.0);
        let w = fpvnet::testutil::rand_vec(ws.iter().product(), 2, -0.1, 0.1);
        let y = conv2d(&x, &w, None, &g);
        let mut best = [f64::MAX; 3];
        for _ in 0..5 {
            let t = Instant::now();
            std::hint::black_box(conv2d(&x, &w, None, &g));
            best[0] = best[0].min(t.elapsed().as_secs_f64() * 1e3);
            // The stem's input is the image, which needs no gradient.
            if name != "stem" {
                let t = Instant::now();
                std::hint::black_box(conv2d_backward_input(&y, &w, &g));
                best[1] = best[1].min(t.elapsed().as_secs_f64() * 1e3);
            } else {
                best[1] = 0.0;
            }
            let t = Instant::now();
            std::hint::black_box(conv2d_backward_weight(&x, &y, &g));
            best[2] = best[2].min(t.elapsed().as_secs_f64() * 1e3);
        }
        let flop = 2.0 * (y.len() * ws[1] * ws[2] * ws[3]) as f64;
        for (t, b) in tot.iter_mut().zip(best) {
            *t += b * count as f64 * 3.0;
        }
        println!("| {name} | {count} | {:.3} | {:.3} | {:.3} | {:.1} | {:.1} | {:.1} |", best[0], best[1], best[2], flop / best[0] / 1e6, flop / best[1] / 1e6, flop / best[2] / 1e6);
    }
    println!("\ntotal, 3 views: fwd {:.1} dx {:.1} dw {:.1} ms", tot[0], tot[1], tot[2]);
}
