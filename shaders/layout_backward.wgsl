// Backward kernels of the layout family (see ops::layout). CPU twins: src/backend/cpu/layout.rs
// (slice_backward, gather_backward).

// slice_backward: dx [outer, n, inner] is dy [outer, end - start, inner] placed at rows
// start..end of the middle axis, zeros elsewhere. One invocation per dx element.
struct SliceBw {
    outer: u32,
    n: u32,
    inner: u32,
    start: u32,
    len: u32,
}

// gather_backward: dx [outer, n, inner], dx[o, r, i] = sum over j in 0..m, in order, of
// dy[o, j, i] where clamp(idx[k]) == r, k = j, or o * m + j when batched. The sum is a gather over
// the indices (each invocation owns its outputs), so it is deterministic and needs no atomics.
struct GatherBw {
    outer: u32,
    n: u32,
    inner: u32,
    m: u32,
    batched: u32,
    chunks: u32,
}

const WG: u32 = WG_1D;
// Inner elements one gather_backward invocation accumulates (one index scan serves them all).
const CH: u32 = GATHER_BW_CHUNK;

@group(0) @binding(0) var<storage, read> dy: array<f32>;
@group(0) @binding(1) var<storage, read_write> dx: array<f32>;
@group(0) @binding(2) var<uniform> ps: SliceBw;

@group(0) @binding(0) var<storage, read> gdy: array<f32>;
@group(0) @binding(1) var<storage, read> gidx: array<u32>;
@group(0) @binding(2) var<storage, read_write> gdx: array<f32>;
@group(0) @binding(3) var<uniform> pg: GatherBw;

fn linear(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG_1D)
fn slice_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = linear(gid, nwg);
    if (q >= ps.outer * ps.n * ps.inner) {
        return;
    }
    let i = q % ps.inner;
    let row = q / ps.inner;
    let k = row % ps.n;
    let o = row / ps.n;
    var v = 0.0;
    if (k >= ps.start && k < ps.start + ps.len) {
        v = dy[(o * ps.len + (k - ps.start)) * ps.inner + i];
    }
    dx[q] = v;
}

@compute @workgroup_size(WG_1D)
fn gather_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = linear(gid, nwg);
    if (q >= pg.outer * pg.n * pg.chunks) {
        return;
    }
    let c = q % pg.chunks;
    let row = q / pg.chunks;
    let r = row % pg.n;
    let o = row / pg.n;
    let i0 = c * CH;
    let cnt = min(CH, pg.inner - i0);
    let kbase = select(0u, o * pg.m, pg.batched != 0u);
    var acc: array<f32, 16>;
    for (var j = 0u; j < pg.m; j++) {
        if (min(gidx[kbase + j], pg.n - 1u) == r) {
            let src = (o * pg.m + j) * pg.inner + i0;
            for (var t = 0u; t < cnt; t++) {
                acc[t] += gdy[src + t];
            }
        }
    }
    let dst = row * pg.inner + i0;
    for (var t = 0u; t < cnt; t++) {
        gdx[dst + t] = acc[t];
    }
}
