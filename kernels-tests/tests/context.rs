//! The GPU context itself: upload / download round trip and adapter presence.

use fpvnet::{Device, Tensor};
use kernels_tests::*;

#[test]
fn upload_download_round_trip() {
    if !gpu_available() {
        return;
    }
    for n in [1usize, 3, 64, 1000, 65537] {
        let v = rand_vec(n, n as u64, -5.0, 5.0);
        let t = Tensor::from_vec(v.clone(), &[n], Device::Gpu).unwrap();
        assert_eq!(t.device(), Device::Gpu);
        assert_eq!(t.to_vec_f32().unwrap(), v, "round trip of {n} floats");
    }
    let idx: Vec<u32> = (0..77).map(|i| i * 3).collect();
    let t = Tensor::from_u32(idx.clone(), &[7, 11], Device::Gpu).unwrap();
    assert_eq!(t.to_vec_u32().unwrap(), idx);
}

#[test]
fn empty_tensors_round_trip() {
    if !gpu_available() {
        return;
    }
    let t = Tensor::from_vec(vec![], &[0, 3], Device::Gpu).unwrap();
    assert!(t.to_vec_f32().unwrap().is_empty());
    assert_eq!(t.to_device(Device::Cpu).unwrap().shape(), &[0, 3]);
    let u = Tensor::from_u32(vec![], &[2, 0], Device::Gpu).unwrap();
    assert!(u.to_vec_u32().unwrap().is_empty());
}

/// Names the adapter the tests run on (`scripts/gpu_check.sh` reports this line).
#[test]
fn adapter_is_named() {
    if !gpu_available() {
        return;
    }
    let ctx = fpvnet::backend::gpu::context().unwrap();
    println!("gpu adapter: {}{}", ctx.describe(), if ctx.is_software() { " [software]" } else { "" });
    assert!(!ctx.describe().trim().is_empty());
}
