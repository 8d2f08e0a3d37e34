// Data movement (see ops::layout). Every kernel moves 32-bit words, whatever the dtype: f32 and
// u32 tensors share them. One invocation per output element.

const WG: u32 = WG_1D;

// strided: out[q] = src[base + sum_d i_d * st[d]] with i the row-major multi-index of q over
// shape sh (rank <= 8, packed 4 per vec4). Serves permute, slice and broadcast_to.
struct Strided {
    numel: u32,
    base: u32,
    rank: u32,
    _pad: u32,
    sh: array<vec4<u32>, MAX_RANK / 4u>,
    st: array<vec4<u32>, MAX_RANK / 4u>,
}

// concat_into: copies src [outer, n, inner] into dst [outer, big_n, inner] at axis offset `at`.
struct Concat {
    outer: u32,
    n: u32,
    inner: u32,
    big_n: u32,
    at: u32,
}

// gather: out[o, j, i] = src[o, idx[k], i] for src [outer, n, inner], k = j, or o * m + j when
// batched; an index >= n is clamped to n - 1 (a kernel cannot report it; see ops::layout::gather).
struct Gather {
    outer: u32,
    n: u32,
    inner: u32,
    m: u32,
    batched: u32,
}

@group(0) @binding(0) var<storage, read> src: array<u32>;
@group(0) @binding(1) var<storage, read_write> dst: array<u32>;
@group(0) @binding(2) var<uniform> ps: Strided;
@group(0) @binding(2) var<uniform> pc: Concat;
// gather: indices at 1, output at 2, params at 3
@group(0) @binding(1) var<storage, read> gidx: array<u32>;
@group(0) @binding(2) var<storage, read_write> gout: array<u32>;
@group(0) @binding(3) var<uniform> pg: Gather;

fn linear(gid: vec3<u32>, nwg: vec3<u32>) -> u32 {
    return gid.x + gid.y * nwg.x * WG;
}

@compute @workgroup_size(WG_1D)
fn strided(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = linear(gid, nwg);
    if (q >= ps.numel) {
        return;
    }
    var rem = q;
    var off = ps.base;
    for (var d = i32(ps.rank) - 1; d >= 0; d--) {
        let ud = u32(d);
        let n = ps.sh[ud / 4u][ud % 4u];
        off += (rem % n) * ps.st[ud / 4u][ud % 4u];
        rem /= n;
    }
    dst[q] = src[off];
}

@compute @workgroup_size(WG_1D)
fn concat_into(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = linear(gid, nwg);
    let block = pc.n * pc.inner;
    if (q >= pc.outer * block) {
        return;
    }
    let o = q / block;
    let r = q % block;
    dst[o * pc.big_n * pc.inner + pc.at * pc.inner + r] = src[q];
}

@compute @workgroup_size(WG_1D)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = linear(gid, nwg);
    if (q >= pg.outer * pg.m * pg.inner) {
        return;
    }
    let i = q % pg.inner;
    let row = q / pg.inner;
    let o = row / pg.m;
    let j = row % pg.m;
    let k = select(j, row, pg.batched != 0u);
    let s = min(gidx[k], pg.n - 1u);
    gout[q] = src[(o * pg.n + s) * pg.inner + i];
}
