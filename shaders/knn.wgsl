// K-nearest-neighbour grouping. CPU twin: src/backend/cpu/knn.rs.
//
// `knn`: one thread per centre, WG centres of one cloud per workgroup. The cloud streams through
// workgroup memory in tiles of TILE points; each thread keeps its K best (distance, index) pairs
// sorted in private memory, inserting after equal distances so ties keep the lower index (points
// arrive in index order). K <= KMAX.
// `knn_gather`: one thread per output element of the [B, M, K, C] groups: xyz minus the centre,
// other channels copied.

const WG: u32 = KNN_WG;
const TILE: u32 = 256u;
const KMAX: u32 = KNN_KMAX;

struct Params {
    b: u32,
    n: u32,
    m: u32,
    c: u32,
    k: u32,
    // Workgroups per cloud in `knn` (ceil(M / WG)).
    tiles: u32,
    // +inf, read at run time: min(x*x, inf) == x*x, but it stops the driver from fusing the
    // products into fma, which would round differently from the CPU and break exact ties.
    inf: f32,
}

@group(0) @binding(0) var<storage, read> points: array<f32>;
@group(0) @binding(1) var<storage, read> centers: array<f32>;
// `knn` writes the indices, `knn_gather` reads them.
@group(0) @binding(2) var<storage, read_write> idx: array<u32>;
// `knn` writes the squared distances here, `knn_gather` the groups.
@group(0) @binding(3) var<storage, read_write> fout: array<f32>;
@group(0) @binding(4) var<uniform> P: Params;

var<workgroup> tx: array<f32, TILE>;
var<workgroup> ty: array<f32, TILE>;
var<workgroup> tz: array<f32, TILE>;

@compute @workgroup_size(WG)
fn knn(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>,
       @builtin(num_workgroups) nwg: vec3<u32>) {
    let g = wid.x + wid.y * nwg.x;
    if (g >= P.b * P.tiles) {
        return;
    }
    let b = g / P.tiles;
    let q = (g % P.tiles) * WG + lid.x;
    let live = q < P.m;
    let n = P.n;
    let c = P.c;
    let k = P.k;
    let inf = P.inf;
    var cx = 0.0;
    var cy = 0.0;
    var cz = 0.0;
    if (live) {
        let o = (b * P.m + q) * 3u;
        cx = centers[o];
        cy = centers[o + 1u];
        cz = centers[o + 2u];
    }
    var bd: array<f32, KMAX>;
    var bi: array<u32, KMAX>;
    var cnt = 0u;
    var worst = 0.0;
    for (var t0 = 0u; t0 < n; t0 += TILE) {
        for (var s = lid.x; s < TILE; s += WG) {
            let i = t0 + s;
            if (i < n) {
                let o = (b * n + i) * c;
                tx[s] = points[o];
                ty[s] = points[o + 1u];
                tz[s] = points[o + 2u];
            }
        }
        workgroupBarrier();
        if (live) {
            let len = min(TILE, n - t0);
            for (var s = 0u; s < len; s++) {
                let dx = tx[s] - cx;
                let dy = ty[s] - cy;
                let dz = tz[s] - cz;
                let d = (min(dx * dx, inf) + min(dy * dy, inf)) + min(dz * dz, inf);
                if (cnt < k || d < worst) {
                    var pos = min(cnt, k - 1u);
                    while (pos > 0u && bd[pos - 1u] > d) {
                        bd[pos] = bd[pos - 1u];
                        bi[pos] = bi[pos - 1u];
                        pos -= 1u;
                    }
                    bd[pos] = d;
                    bi[pos] = t0 + s;
                    cnt = min(cnt + 1u, k);
                    worst = bd[k - 1u];
                }
            }
        }
        workgroupBarrier();
    }
    if (live) {
        let o = (b * P.m + q) * k;
        for (var j = 0u; j < k; j++) {
            idx[o + j] = bi[j];
            fout[o + j] = bd[j];
        }
    }
}

@compute @workgroup_size(WG_1D)
fn knn_gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * WG_1D;
    let c = P.c;
    if (e >= P.b * P.m * P.k * c) {
        return;
    }
    let ch = e % c;
    let r = e / c;
    let bq = r / P.k;
    let b = bq / P.m;
    let v = points[(b * P.n + idx[r]) * c + ch];
    if (ch < 3u) {
        fout[e] = v - centers[bq * 3u + ch];
    } else {
        fout[e] = v;
    }
}
