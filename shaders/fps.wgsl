// Farthest point sampling: one workgroup per cloud. CPU twin: src/backend/cpu/fps.rs.
//
// Thread t owns points t, t + WG, t + 2 WG, ... and their running min-distances, so the update
// needs no synchronisation; only the per-iteration argmax is shared: each thread's best, then
// 16 partial bests (one per 16 threads), then every thread scans those 16 itself, which is two
// barriers per sampled point. Ties go to the lower index at every level.
//
// `fps_shared` keeps the min-distances in workgroup memory (N <= SHARED_CAP, ~30 KiB in all);
// `fps_global` keeps them in a scratch buffer of B*N floats for any N.

const WG: u32 = WG_1D;
const SHARED_CAP: u32 = FPS_SHARED_CAP;
// Same start value and chosen marker as the CPU (FLT_MAX = f32::MAX, CHOSEN = -1).
const CHOSEN: f32 = -1.0;

struct Params {
    b: u32,
    n: u32,
    m: u32,
    c: u32,
    start: u32,
    // +inf, read at run time: min(x*x, inf) == x*x, but it stops the driver from fusing the
    // products into fma, which would round differently from the CPU and break exact ties.
    inf: f32,
}

// Both entry points read `points` and write `out`; the uniform sits after the buffers each is
// given, so `P` (fps_shared) and `scratch` (fps_global) share binding 2. That is valid WGSL:
// bindings only have to be unique among the globals one entry point uses.
@group(0) @binding(0) var<storage, read> points: array<f32>;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;
@group(0) @binding(2) var<uniform> P: Params;
@group(0) @binding(2) var<storage, read_write> scratch: array<f32>;
@group(0) @binding(3) var<uniform> PG: Params;

var<workgroup> red_v: array<f32, WG>;
var<workgroup> red_i: array<u32, WG>;
var<workgroup> part_v: array<f32, 16>;
var<workgroup> part_i: array<u32, 16>;
var<workgroup> md_shared: array<f32, SHARED_CAP>;

fn dist2(i: u32, c: u32, cx: f32, cy: f32, cz: f32, inf: f32) -> f32 {
    let dx = points[i * c] - cx;
    let dy = points[i * c + 1u] - cy;
    let dz = points[i * c + 2u] - cz;
    return (min(dx * dx, inf) + min(dy * dy, inf)) + min(dz * dz, inf);
}

fn better(v: f32, i: u32, bv: f32, bi: u32) -> bool {
    return v > bv || (v == bv && i < bi);
}

// The shared argmax: the workgroup-wide best of each thread's (v, i), lowest index on ties.
// Every thread returns the same index.
fn argmax(t: u32, v: f32, i: u32) -> u32 {
    red_v[t] = v;
    red_i[t] = i;
    workgroupBarrier();
    if (t < 16u) {
        var bv = red_v[t * 16u];
        var bi = red_i[t * 16u];
        for (var s = 1u; s < 16u; s++) {
            let cv = red_v[t * 16u + s];
            let ci = red_i[t * 16u + s];
            if (better(cv, ci, bv, bi)) {
                bv = cv;
                bi = ci;
            }
        }
        part_v[t] = bv;
        part_i[t] = bi;
    }
    workgroupBarrier();
    var bv = part_v[0];
    var bi = part_i[0];
    for (var s = 1u; s < 16u; s++) {
        if (better(part_v[s], part_i[s], bv, bi)) {
            bv = part_v[s];
            bi = part_i[s];
        }
    }
    return bi;
}

@compute @workgroup_size(WG)
fn fps_shared(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = wid.x + wid.y * nwg.x;
    if (b >= P.b) {
        return;
    }
    let t = lid.x;
    let n = P.n;
    let c = P.c;
    let base = b * n;
    let inf = P.inf;
    for (var i = t; i < n; i += WG) {
        md_shared[i] = FLT_MAX;
    }
    var cur = P.start;
    if (cur % WG == t) {
        md_shared[cur] = CHOSEN;
    }
    if (t == 0u) {
        out[b * P.m] = cur;
    }
    for (var j = 1u; j < P.m; j++) {
        let p = (base + cur) * c;
        let cx = points[p];
        let cy = points[p + 1u];
        let cz = points[p + 2u];
        var bv = -3.0;
        var bi = 0u;
        for (var i = t; i < n; i += WG) {
            let nd = min(md_shared[i], dist2(base + i, c, cx, cy, cz, inf));
            md_shared[i] = nd;
            // Strictly greater: a thread's indices only grow, so its first maximum stays.
            if (nd > bv) {
                bv = nd;
                bi = i;
            }
        }
        cur = argmax(t, bv, bi);
        if (cur % WG == t) {
            md_shared[cur] = CHOSEN;
        }
        if (t == 0u) {
            out[b * P.m + j] = cur;
        }
    }
}

// As fps_shared, with the min-distances in scratch[b * N + i] (any N). Each slot is only ever
// touched by its owning thread, so no storage barrier is needed.
@compute @workgroup_size(WG)
fn fps_global(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
              @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = wid.x + wid.y * nwg.x;
    if (b >= PG.b) {
        return;
    }
    let t = lid.x;
    let n = PG.n;
    let c = PG.c;
    let base = b * n;
    let inf = PG.inf;
    for (var i = t; i < n; i += WG) {
        scratch[base + i] = FLT_MAX;
    }
    var cur = PG.start;
    if (cur % WG == t) {
        scratch[base + cur] = CHOSEN;
    }
    if (t == 0u) {
        out[b * PG.m] = cur;
    }
    for (var j = 1u; j < PG.m; j++) {
        let p = (base + cur) * c;
        let cx = points[p];
        let cy = points[p + 1u];
        let cz = points[p + 2u];
        var bv = -3.0;
        var bi = 0u;
        for (var i = t; i < n; i += WG) {
            let nd = min(scratch[base + i], dist2(base + i, c, cx, cy, cz, inf));
            scratch[base + i] = nd;
            if (nd > bv) {
                bv = nd;
                bi = i;
            }
        }
        cur = argmax(t, bv, bi);
        if (cur % WG == t) {
            scratch[base + cur] = CHOSEN;
        }
        if (t == 0u) {
            out[b * PG.m + j] = cur;
        }
    }
}
