//! `layout` on the GPU against the CPU, and the CPU against brute-force index arithmetic:
//! every permutation of rank 3 and 4, transposes, slices and concat along each axis, gathers
//! with repeated indices, gather_rows, broadcast_to, u32 tensors, and error messages.
//!
//! Tolerance: none — these ops move data, so GPU and CPU must agree bit for bit (atol = rtol = 0).

use fpvnet::ops::layout;
use fpvnet::{Device, Tensor};
use kernels_tests::*;

fn perms(n: usize) -> Vec<Vec<usize>> {
    if n == 0 {
        return vec![vec![]];
    }
    let mut out = Vec::new();
    for p in perms(n - 1) {
        for at in 0..=p.len() {
            let mut q = p.clone();
            q.insert(at, n - 1);
            out.push(q);
        }
    }
    out
}

/// Element of a contiguous tensor at a multi-index.
fn at(v: &[f32], shape: &[usize], idx: &[usize]) -> f32 {
    let mut off = 0;
    for (d, &i) in idx.iter().enumerate() {
        off = off * shape[d] + i;
    }
    v[off]
}

/// Row-major multi-index of flat position `q`.
fn unravel(mut q: usize, shape: &[usize]) -> Vec<usize> {
    let mut idx = vec![0; shape.len()];
    for d in (0..shape.len()).rev() {
        idx[d] = q % shape[d];
        q /= shape[d];
    }
    idx
}

#[test]
fn permute_rank3_and_rank4_all_permutations() {
    for shape in [vec![3usize, 5, 7], vec![2, 3, 1, 5], vec![4, 1, 3, 6]] {
        let x = rand_tensor(&shape, shape.len() as u64);
        let xv = x.to_vec_f32().unwrap();
        for p in perms(shape.len()) {
            let y = layout::permute(&x, &p).unwrap();
            let yv = y.to_vec_f32().unwrap();
            for (q, &got) in yv.iter().enumerate() {
                let oi = unravel(q, y.shape());
                let mut ii = vec![0; shape.len()];
                for (o, &d) in p.iter().enumerate() {
                    ii[d] = oi[o];
                }
                assert_eq!(got, at(&xv, &shape, &ii), "cpu permute {shape:?} by {p:?} at {oi:?}");
            }
            if gpu_available() {
                parity(&format!("permute {shape:?} {p:?}"), &[x.clone()], 0.0, 0.0, |t| Ok(vec![layout::permute(&t[0], &p)?]));
            }
        }
    }
}

#[test]
fn permute_attention_heads_and_transpose() {
    // the attention head split [B, L, H, Dh] -> [B, H, L, Dh] at a small size, odd L
    let x = rand_tensor(&[2, 37, 4, 8], 5);
    let y = layout::permute(&x, &[0, 2, 1, 3]).unwrap();
    assert_eq!(y.shape(), &[2, 4, 37, 8]);
    let t = layout::transpose(&x, 1, 2).unwrap();
    assert_eq!(t.to_vec_f32().unwrap(), y.to_vec_f32().unwrap());
    if gpu_available() {
        parity("permute heads", &[x.clone()], 0.0, 0.0, |t| Ok(vec![layout::permute(&t[0], &[0, 2, 1, 3])?]));
        parity("transpose 0 3", &[x], 0.0, 0.0, |t| Ok(vec![layout::transpose(&t[0], 0, 3)?]));
    }
}

#[test]
fn slice_every_axis() {
    let shape = [3usize, 300, 5];
    let x = rand_tensor(&shape, 7);
    let xv = x.to_vec_f32().unwrap();
    for axis in 0..3 {
        let n = shape[axis];
        for (s, e) in [(0, n), (1, n - 1), (n / 2, n / 2 + 1), (2, 2)] {
            let y = layout::slice(&x, axis, s, e).unwrap();
            let yv = y.to_vec_f32().unwrap();
            for (q, &got) in yv.iter().enumerate() {
                let mut ii = unravel(q, y.shape());
                ii[axis] += s;
                assert_eq!(got, at(&xv, &shape, &ii), "cpu slice axis {axis} {s}..{e}");
            }
            // (empty results are not read back from the GPU: Tensor::to_vec_f32 of a 0-byte GPU
            // buffer trips bytemuck's alignment check in tensor/mod.rs)
            if gpu_available() && s < e {
                parity(&format!("slice axis {axis} {s}..{e}"), &[x.clone()], 0.0, 0.0, |t| Ok(vec![layout::slice(&t[0], axis, s, e)?]));
            }
        }
    }
}

#[test]
fn concat_every_axis() {
    let base = [2usize, 3, 129];
    for axis in 0..3 {
        let mut shapes = vec![base.to_vec(), base.to_vec(), base.to_vec()];
        shapes[1][axis] = 1;
        shapes[2][axis] = 4;
        let xs: Vec<Tensor> = shapes.iter().enumerate().map(|(i, s)| rand_tensor(s, 40 + i as u64)).collect();
        let refs: Vec<&Tensor> = xs.iter().collect();
        let y = layout::concat(&refs, axis).unwrap();
        // every output element comes from the part covering its position along the axis
        let yv = y.to_vec_f32().unwrap();
        for (q, &got) in yv.iter().enumerate() {
            let mut ii = unravel(q, y.shape());
            let mut part = 0;
            while ii[axis] >= shapes[part][axis] {
                ii[axis] -= shapes[part][axis];
                part += 1;
            }
            assert_eq!(got, at(&xs[part].to_vec_f32().unwrap(), &shapes[part], &ii), "cpu concat axis {axis}");
        }
        if gpu_available() {
            parity(&format!("concat axis {axis}"), &xs, 0.0, 0.0, |t| Ok(vec![layout::concat(&t.iter().collect::<Vec<_>>(), axis)?]));
        }
    }
}

#[test]
fn gather_repeated_indices_every_axis() {
    let shape = [4usize, 6, 3];
    let x = rand_tensor(&shape, 9);
    let xv = x.to_vec_f32().unwrap();
    for axis in 0..3 {
        let n = shape[axis] as u32;
        let idx: Vec<u32> = vec![n - 1, 0, n - 1, 1 % n, n - 1, 0, 0];
        let it = Tensor::from_u32(idx.clone(), &[idx.len()], Device::Cpu).unwrap();
        let y = layout::gather(&x, axis, &it).unwrap();
        let yv = y.to_vec_f32().unwrap();
        for (q, &got) in yv.iter().enumerate() {
            let mut ii = unravel(q, y.shape());
            ii[axis] = idx[ii[axis]] as usize;
            assert_eq!(got, at(&xv, &shape, &ii), "cpu gather axis {axis}");
        }
        if gpu_available() {
            parity(&format!("gather axis {axis}"), &[x.clone(), it.clone()], 0.0, 0.0, |t| Ok(vec![layout::gather(&t[0], axis, &t[1])?]));
        }
    }
}

#[test]
fn gather_rows_batches_and_u32_data() {
    // FPS-style: B = 3 clouds of N = 300 points with C = 3, M = 70 indices per cloud, repeats included
    let (b, n, c, m) = (3usize, 300usize, 3usize, 70usize);
    let x = rand_tensor(&[b, n, c], 11);
    let idx: Vec<u32> = (0..b * m).map(|i| ((i * 7919) % n) as u32).collect();
    let it = Tensor::from_u32(idx.clone(), &[b, m], Device::Cpu).unwrap();
    let y = layout::gather_rows(&x, &it).unwrap();
    assert_eq!(y.shape(), &[b, m, c]);
    let xv = x.to_vec_f32().unwrap();
    let yv = y.to_vec_f32().unwrap();
    for bb in 0..b {
        for j in 0..m {
            for k in 0..c {
                assert_eq!(yv[(bb * m + j) * c + k], xv[(bb * n + idx[bb * m + j] as usize) * c + k]);
            }
        }
    }
    // u32 payload (indices of indices): the same kernels move the words untouched
    let u = Tensor::from_u32((0..(b * n * 2) as u32).map(|v| v * 2_654_435_761).collect(), &[b, n, 2], Device::Cpu).unwrap();
    if gpu_available() {
        parity("gather_rows f32", &[x, it.clone()], 0.0, 0.0, |t| Ok(vec![layout::gather_rows(&t[0], &t[1])?]));
        parity("gather_rows u32", &[u.clone(), it.clone()], 0.0, 0.0, |t| Ok(vec![layout::gather_rows(&t[0], &t[1])?]));
        parity("u32 permute/slice/concat/gather", &[u, it.clone()], 0.0, 0.0, |t| {
            let flat = layout::reshape(&t[1], &[b * m])?;
            Ok(vec![
                layout::permute(&t[0], &[2, 0, 1])?,
                layout::slice(&t[0], 1, 5, 77)?,
                layout::concat(&[&t[0], &t[0]], 2)?,
                layout::gather(&t[0], 1, &flat)?,
            ])
        });
    }
}

#[test]
fn broadcast_to_shapes() {
    let x = Tensor::from_vec(vec![1., 2., 3.], &[3, 1], Device::Cpu).unwrap();
    let y = layout::broadcast_to(&x, &[2, 3, 4]).unwrap();
    let yv = y.to_vec_f32().unwrap();
    for (q, &v) in yv.iter().enumerate() {
        assert_eq!(v, [1., 2., 3.][(q / 4) % 3]);
    }
    if gpu_available() {
        let z = rand_tensor(&[1, 5, 1, 3], 3);
        parity("broadcast [3,1]->[2,3,4]", &[x.clone()], 0.0, 0.0, |t| Ok(vec![layout::broadcast_to(&t[0], &[2, 3, 4])?]));
        parity("broadcast [1,5,1,3]->[2,5,7,3]", &[z], 0.0, 0.0, |t| Ok(vec![layout::broadcast_to(&t[0], &[2, 5, 7, 3])?]));
    }
}

#[test]
fn gpu_gather_clamps_out_of_range_indices() {
    if !gpu_available() {
        return;
    }
    let x = Tensor::from_vec(vec![0., 1., 2., 3., 4., 5.], &[3, 2], Device::Gpu).unwrap();
    let idx = Tensor::from_u32(vec![1, 7], &[2], Device::Gpu).unwrap();
    let y = layout::gather(&x, 0, &idx).unwrap();
    assert_eq!(y.to_vec_f32().unwrap(), vec![2., 3., 4., 5.], "index 7 is clamped to the last row");
}

#[test]
fn errors_name_the_op_and_shapes() {
    let x = rand_tensor(&[2, 3, 4], 1);
    let e = layout::permute(&x, &[0, 0, 1]).unwrap_err().to_string();
    assert!(e.contains("permute") && e.contains("[2, 3, 4]"), "{e}");
    let e = layout::slice(&x, 1, 2, 5).unwrap_err().to_string();
    assert!(e.contains("slice") && e.contains("2..5") && e.contains("[2, 3, 4]"), "{e}");
    let z = rand_tensor(&[2, 5, 3], 2);
    let e = layout::concat(&[&x, &z], 1).unwrap_err().to_string();
    assert!(e.contains("concat") && e.contains("[2, 3, 4]") && e.contains("[2, 5, 3]"), "{e}");
    let idx = Tensor::from_u32(vec![0, 3, 1], &[3], Device::Cpu).unwrap();
    let e = layout::gather(&x, 1, &idx).unwrap_err().to_string();
    assert!(e.contains("gather") && e.contains("index 3") && e.contains("position 1"), "{e}");
    let e = layout::gather_rows(&x, &Tensor::from_u32(vec![0, 9], &[2, 1], Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(e.contains("gather_rows") && e.contains("index 9"), "{e}");
    let e = layout::gather_rows(&x, &Tensor::from_u32(vec![0; 3], &[3, 1], Device::Cpu).unwrap()).unwrap_err().to_string();
    assert!(e.contains("gather_rows") && e.contains("[2, 3, 4]") && e.contains("[3, 1]"), "{e}");
    let e = layout::broadcast_to(&x, &[2, 5, 4]).unwrap_err().to_string();
    assert!(e.contains("broadcast_to") && e.contains("[2, 3, 4]") && e.contains("[2, 5, 4]"), "{e}");
    let e = layout::reshape(&x, &[5, 5]).unwrap_err().to_string();
    assert!(e.contains("reshape") && e.contains("[5, 5]"), "{e}");
}

/// GPU-vs-CPU gradients of every layout op. Tolerance: exact (0, 0) for the ops whose backward
/// only moves data or adds in a fixed order (reshape, permute, slice, concat, gather, gather_rows:
/// the scatter-add sums each row's contributions in index order on both devices);
/// 1e-5 + 1e-5 |cpu| for broadcast_to, whose backward is a reduction summed in a different order.
#[test]
fn gradients_match_cpu_and_stay_on_gpu() {
    if !gpu_available() {
        return;
    }
    use fpvnet::autograd::input_grads;
    type F = Box<dyn Fn(&[Tensor]) -> fpvnet::Result<Tensor>>;
    let check = |what: &str, ins: Vec<Tensor>, tol: f32, f: F| {
        parity(what, &ins, tol, tol, |t| {
            let out = input_grads(&f, t, 31)?;
            for g in &out {
                assert_eq!(g.device(), t[0].device(), "{what}: gradients stay on the inputs' device");
            }
            Ok(out)
        });
    };
    let x = rand_tensor(&[3, 5, 7], 70);
    check("d reshape", vec![x.clone()], 0.0, Box::new(|t| layout::reshape(&t[0], &[15, 7])));
    for dims in [[2usize, 0, 1], [1, 2, 0], [0, 2, 1]] {
        check(&format!("d permute {dims:?}"), vec![x.clone()], 0.0, Box::new(move |t| layout::permute(&t[0], &dims)));
    }
    for axis in 0..3 {
        let n = x.shape()[axis];
        check(&format!("d slice axis {axis}"), vec![x.clone()], 0.0, Box::new(move |t| layout::slice(&t[0], axis, 1, n - 1)));
        let mut s = x.shape().to_vec();
        s[axis] = 2;
        let y = rand_tensor(&s, 71 + axis as u64);
        check(&format!("d concat axis {axis}"), vec![x.clone(), y], 0.0, Box::new(move |t| layout::concat(&[&t[0], &t[1], &t[0]], axis)));
    }
    // Repeats, a row never gathered, and an inner extent (7 * 5 = 35) past one 16-element chunk.
    let idx = Tensor::from_u32(vec![4, 0, 4, 2, 4, 4, 1, 0], &[8], Device::Cpu).unwrap();
    check("d gather axis 1", vec![x.clone(), idx.clone()], 0.0, Box::new(|t| layout::gather(&t[0], 1, &t[1])));
    let i0 = Tensor::from_u32(vec![2, 2, 0, 2], &[4], Device::Cpu).unwrap();
    check("d gather axis 0", vec![x.clone(), i0], 0.0, Box::new(|t| layout::gather(&t[0], 0, &t[1])));
    let big = rand_tensor(&[300, 37], 72);
    let ib = Tensor::from_u32((0..1000u32).map(|i| (i * 7919) % 290).collect(), &[1000], Device::Cpu).unwrap();
    check("d gather 300 rows", vec![big, ib], 0.0, Box::new(|t| layout::gather(&t[0], 0, &t[1])));
    let rows = Tensor::from_u32((0..3 * 11).map(|i| (i * 13 % 5) as u32).collect(), &[3, 11], Device::Cpu).unwrap();
    check("d gather_rows", vec![x.clone(), rows], 0.0, Box::new(|t| layout::gather_rows(&t[0], &t[1])));
    let v = rand_tensor(&[5, 1], 73);
    check("d broadcast_to", vec![v], 1e-5, Box::new(|t| layout::broadcast_to(&t[0], &[3, 5, 9])));
}
