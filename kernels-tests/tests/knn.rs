//! KNN grouping on the GPU against the CPU path. Indices are compared exactly (u32, both backends
//! compute identical f32 distances); dist2 and groups with atol 1e-5, rtol 0 (in fact they match
//! exactly, being the same f32 operations).

use fpvnet::ops::knn::knn_group;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

const ATOL: f32 = 1e-5;

fn grid(shape: &[usize], seed: u64) -> Tensor {
    let n = shape.iter().product();
    let v: Vec<f32> = rand_vec(n, seed, -3.0, 3.0).into_iter().map(f32::floor).collect();
    Tensor::from_vec(v, shape, Device::Cpu).unwrap()
}

fn check(what: &str, points: Tensor, centers: Tensor, k: usize) {
    parity(what, &[points, centers], ATOL, 0.0, |ins| {
        let r = knn_group(&ins[0], &ins[1], k)?;
        Ok(vec![r.indices, r.dist2, r.groups])
    });
}

/// Centres drawn from the points themselves (as after FPS), so each should find itself first.
fn centres_from(points: &Tensor, m: usize) -> Tensor {
    let (b, n, c) = (points.shape()[0], points.shape()[1], points.shape()[2]);
    let p = points.to_vec_f32().unwrap();
    let mut v = Vec::new();
    for bi in 0..b {
        for j in 0..m {
            let i = (j * 7919) % n;
            v.extend_from_slice(&p[(bi * n + i) * c..(bi * n + i) * c + 3]);
        }
    }
    Tensor::from_vec(v, &[b, m, 3], Device::Cpu).unwrap()
}

#[test]
fn random_float_clouds() {
    if !gpu_available() {
        return;
    }
    check("b1 n1000 m37 k16 c3", rand_tensor(&[1, 1000, 3], 1), rand_tensor(&[1, 37, 3], 2), 16);
    check("b3 n300 m70 k32 c6", rand_tensor(&[3, 300, 6], 3), rand_tensor(&[3, 70, 3], 4), 32);
    check("b2 n65 m5 k64 c4", rand_tensor(&[2, 65, 4], 5), rand_tensor(&[2, 5, 3], 6), 64);
    check("b1 n10 m1 k1", rand_tensor(&[1, 10, 3], 7), rand_tensor(&[1, 1, 3], 8), 1);
}

#[test]
fn integer_coordinates_with_exact_ties_and_duplicates() {
    if !gpu_available() {
        return;
    }
    // Values in {-3..2}: thousands of exact ties and duplicate points.
    let p = grid(&[2, 513, 3], 9);
    check("grid b2 n513 m65 k32 c3", p.clone(), centres_from(&p, 65), 32);
    let p6 = grid(&[2, 200, 6], 10);
    check("grid b2 n200 m19 k24 c6", p6.clone(), centres_from(&p6, 19), 24);
    check("grid centres off the points", grid(&[1, 300, 3], 11), grid(&[1, 17, 3], 12), 20);
}

#[test]
fn k_equal_n() {
    if !gpu_available() {
        return;
    }
    let p = grid(&[2, 50, 6], 13);
    check("k = n = 50", p.clone(), centres_from(&p, 9), 50);
    check("k = n = 64 random", rand_tensor(&[1, 64, 3], 14), rand_tensor(&[1, 3, 3], 15), 64);
}

#[test]
fn centre_finds_itself_first_on_the_gpu() {
    if !gpu_available() {
        return;
    }
    let p = rand_tensor(&[1, 500, 3], 16);
    let c = centres_from(&p, 20);
    let r = knn_group(&p.to_device(Device::Gpu).unwrap(), &c.to_device(Device::Gpu).unwrap(), 8).unwrap();
    let idx = r.indices.to_vec_u32().unwrap();
    let d = r.dist2.to_vec_f32().unwrap();
    for j in 0..20 {
        assert_eq!(idx[j * 8], ((j * 7919) % 500) as u32, "centre {j}");
        assert_eq!(d[j * 8], 0.0);
    }
}

#[test]
fn errors_name_the_op_and_shapes() {
    let p = rand_tensor(&[2, 10, 3], 1);
    let c = rand_tensor(&[2, 4, 3], 2);
    let e = knn_group(&p, &c, 11).unwrap_err().to_string();
    assert!(e.contains("knn_group") && e.contains("K = 11") && e.contains("N = 10"), "{e}");
    assert!(knn_group(&p, &c, 0).unwrap_err().to_string().contains("K"));
    let e = knn_group(&p, &rand_tensor(&[3, 4, 3], 3), 2).unwrap_err().to_string();
    assert!(e.contains("batch") && e.contains("[3, 4, 3]"), "{e}");
    assert!(knn_group(&rand_tensor(&[2, 10, 2], 4), &c, 2).is_err());
    assert!(knn_group(&p, &rand_tensor(&[2, 4, 2], 5), 2).is_err());
    let empty = knn_group(&p, &rand_tensor(&[2, 0, 3], 6), 3).unwrap();
    assert_eq!(empty.groups.shape(), &[2, 0, 3, 3]);
    if gpu_available() {
        let pg = rand_tensor(&[1, 100, 3], 7).to_device(Device::Gpu).unwrap();
        let cg = rand_tensor(&[1, 2, 3], 8).to_device(Device::Gpu).unwrap();
        let e = knn_group(&pg, &cg, 65).unwrap_err().to_string();
        assert!(e.contains("K <= 64"), "{e}");
        assert!(knn_group(&pg, &c, 2).is_err(), "mixed devices");
    }
}

#[test]
fn paper_size_groups() {
    if !gpu_available() {
        return;
    }
    // 256 centres x 4096 points, K = 32, with rgb: the CPU prunes by blocks, the shader scans all.
    let p = rand_tensor(&[1, 4096, 6], 30);
    check("b1 n4096 m256 k32 c6", p.clone(), centres_from(&p, 256), 32);
    let g = grid(&[1, 4096, 3], 31);
    check("grid b1 n4096 m256 k32", g.clone(), centres_from(&g, 256), 32);
}
