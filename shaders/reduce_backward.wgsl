// Backward kernels of the reduce family (see ops::reduce). CPU twin: src/backend/cpu/reduce.rs
// (max_backward). Sum and mean backward are broadcasts (ops::layout::broadcast_to).

// max_backward: dx [outer, n, inner], dx[o, k, i] = dy[o, i] if k == argmax[o, i], else 0: the
// whole gradient goes to the element the forward picked (the first maximum). One invocation per
// dx element.
struct MaxBw {
    outer: u32,
    n: u32,
    inner: u32,
}

const WG: u32 = WG_1D;

@group(0) @binding(0) var<storage, read> dy: array<f32>;
@group(0) @binding(1) var<storage, read> argmax: array<u32>;
@group(0) @binding(2) var<storage, read_write> dx: array<f32>;
@group(0) @binding(3) var<uniform> p: MaxBw;

@compute @workgroup_size(WG_1D)
fn max_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = gid.x + gid.y * nwg.x * WG;
    if (q >= p.outer * p.n * p.inner) {
        return;
    }
    let i = q % p.inner;
    let row = q / p.inner;
    let k = row % p.n;
    let o = row / p.n;
    let j = o * p.inner + i;
    dx[q] = select(0.0, dy[j], argmax[j] == k);
}
