//! FPS on the GPU against the CPU path. Indices are compared exactly (u32): both backends compute
//! the same f32 distances bit for bit, so even exact ties must resolve the same way.

use fpvnet::ops::fps::fps;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

fn cloud(b: usize, n: usize, c: usize, seed: u64) -> Tensor {
    rand_tensor(&[b, n, c], seed)
}

/// Integer coordinates on a small grid: many exact distance ties and duplicate points.
fn grid_cloud(b: usize, n: usize, seed: u64) -> Tensor {
    let v: Vec<f32> = rand_vec(b * n * 3, seed, 0.0, 4.0).into_iter().map(f32::floor).collect();
    Tensor::from_vec(v, &[b, n, 3], Device::Cpu).unwrap()
}

fn check(what: &str, points: Tensor, m: usize, start: Option<usize>) {
    // Tolerance: none — u32 indices must match exactly.
    parity(what, &[points], 0.0, 0.0, |ins| Ok(vec![fps(&ins[0], m, start)?]));
}

#[test]
fn random_clouds_not_multiples_of_the_workgroup() {
    if !gpu_available() {
        return;
    }
    check("b1 n1000 m37", cloud(1, 1000, 3, 1), 37, None);
    check("b3 n257 m64 start 5", cloud(3, 257, 3, 2), 64, Some(5));
    check("b2 n100 m9 c6", cloud(2, 100, 6, 3), 9, None);
    check("b1 n1 m1", cloud(1, 1, 3, 4), 1, None);
    check("b2 n31 m1", cloud(2, 31, 3, 5), 1, Some(30));
}

#[test]
fn m_equal_n_and_duplicates() {
    if !gpu_available() {
        return;
    }
    check("b2 n300 m300 grid", grid_cloud(2, 300, 6), 300, None);
    check("b1 n77 m77 random", cloud(1, 77, 3, 7), 77, Some(3));
    // All points equal: every distance ties at 0.
    check("all equal", Tensor::full(&[2, 40, 3], 0.5, Device::Cpu).unwrap(), 40, Some(1));
    let got = fps(&grid_cloud(1, 300, 6).to_device(Device::Gpu).unwrap(), 300, None).unwrap().to_vec_u32().unwrap();
    let mut sorted = got.clone();
    sorted.sort();
    assert_eq!(sorted, (0..300).collect::<Vec<u32>>(), "M = N on the gpu is a permutation");
}

#[test]
fn beyond_workgroup_memory_uses_the_global_path() {
    if !gpu_available() {
        return;
    }
    // N > SHARED_CAP (7168) takes fps_global; small M keeps lavapipe quick.
    check("b2 n7500 m12 global path", cloud(2, 7500, 3, 8), 12, None);
    check("b1 n7168 m12 shared path edge", grid_cloud(1, 7168, 9), 12, None);
}

#[test]
fn m_zero_and_errors() {
    let p = cloud(2, 10, 3, 9);
    assert_eq!(fps(&p, 0, None).unwrap().shape(), &[2, 0]);
    let e = fps(&p, 11, None).unwrap_err().to_string();
    assert!(e.contains("fps") && e.contains("M = 11") && e.contains("N = 10"), "{e}");
    let e = fps(&p, 3, Some(10)).unwrap_err().to_string();
    assert!(e.contains("fps") && e.contains("start"), "{e}");
    assert!(fps(&rand_tensor(&[2, 10, 2], 1), 3, None).is_err());
    assert!(fps(&rand_tensor(&[10, 3], 1), 3, None).is_err());
    if gpu_available() {
        let g = p.to_device(Device::Gpu).unwrap();
        let z = fps(&g, 0, None).unwrap();
        assert_eq!((z.shape(), z.device()), (&[2usize, 0][..], Device::Gpu));
        assert!(fps(&g, 11, None).is_err());
    }
}

#[test]
fn paper_size_cloud() {
    if !gpu_available() {
        return;
    }
    // 4096 -> 256 as in the model (the CPU path prunes by Morton blocks, the shader scans
    // everything: the same indices are the check that pruning is exact).
    check("b2 n4096 m256", cloud(2, 4096, 3, 21), 256, None);
    check("b1 n4096 m256 grid", grid_cloud(1, 4096, 22), 256, Some(17));
}
