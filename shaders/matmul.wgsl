// Batched tiled GEMM: C[z] = opA[z] (M x K) * opB[z] (K x N) (+ bias[N] on every row).
// CPU twin: src/backend/cpu/matmul.rs. Any M, N, K (tiles are bounds-checked); transposes are
// strides (A element (i, p) is a[a_base + i*rsa + p*csa], likewise B), so one kernel serves all
// four layouts. One workgroup computes a 64x64 tile of C; each of its 256 threads a 4x4 block
// strided by 16 (so neighbouring threads write neighbouring columns); K is staged through
// workgroup memory 16 at a time.

struct Params {
    m: u32,
    n: u32,
    k: u32,
    rsa: u32,
    csa: u32,
    rsb: u32,
    csb: u32,
    a_bs: u32,   // elements between A matrices
    b_bs: u32,   // elements between B matrices (0: one B for every batch item)
    has_bias: u32,
    z0: u32,     // first batch item of this dispatch (batches over 65535 take several)
    trans_a: u32,
    trans_b: u32,
}

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

const TM: u32 = MATMUL_TILE;
const TN: u32 = MATMUL_TILE;
const TK: u32 = 16u;

// [TK][TM] and [TK][TN]: a k-slice of A's rows and B's columns, so the inner loop reads both
// with unit stride across threads.
var<workgroup> As: array<f32, 1024>;
var<workgroup> Bs: array<f32, 1024>;

@compute @workgroup_size(16, 16, 1)
fn matmul(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let tid = lid.y * 16u + lid.x;
    let row0 = wid.y * TM;
    let col0 = wid.x * TN;
    let z = wid.z + p.z0;
    let a_base = z * p.a_bs;
    let b_base = z * p.b_bs;

    // Row r of this thread's 4x4 block is acc[r]; plain vec4 variables, not an indexed array,
    // so they stay in registers (an indexed private array spills, badly on llvmpipe).
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);

    for (var k0 = 0u; k0 < p.k; k0 += TK) {
        // Each thread stages 4 elements of each tile; the element-to-thread map follows the
        // stored layout so consecutive threads read consecutive addresses.
        for (var r = 0u; r < 4u; r++) {
            let e = tid + r * 256u;
            var i: u32;
            var kk: u32;
            if (p.trans_a == 0u) {
                kk = e % TK;
                i = e / TK;
            } else {
                i = e % TM;
                kk = e / TM;
            }
            let gi = row0 + i;
            let gk = k0 + kk;
            var v = 0.0;
            if (gi < p.m && gk < p.k) {
                v = a[a_base + gi * p.rsa + gk * p.csa];
            }
            As[kk * TM + i] = v;

            var j: u32;
            var kb: u32;
            if (p.trans_b == 0u) {
                j = e % TN;
                kb = e / TN;
            } else {
                kb = e % TK;
                j = e / TK;
            }
            let gj = col0 + j;
            let gkb = k0 + kb;
            var w = 0.0;
            if (gj < p.n && gkb < p.k) {
                w = b[b_base + gkb * p.rsb + gj * p.csb];
            }
            Bs[kb * TN + j] = w;
        }
        workgroupBarrier();

        for (var kk = 0u; kk < TK; kk++) {
            let ao = kk * TM + lid.y;
            let bo = kk * TN + lid.x;
            let bv = vec4<f32>(Bs[bo], Bs[bo + 16u], Bs[bo + 32u], Bs[bo + 48u]);
            acc0 = fma(vec4<f32>(As[ao]), bv, acc0);
            acc1 = fma(vec4<f32>(As[ao + 16u]), bv, acc1);
            acc2 = fma(vec4<f32>(As[ao + 32u]), bv, acc2);
            acc3 = fma(vec4<f32>(As[ao + 48u]), bv, acc3);
        }
        workgroupBarrier();
    }

    let c_base = z * p.m * p.n;
    for (var r = 0u; r < 4u; r++) {
        let gi = row0 + lid.y + 16u * r;
        if (gi >= p.m) {
            continue;
        }
        for (var s = 0u; s < 4u; s++) {
            let gj = col0 + lid.x + 16u * s;
            if (gj < p.n) {
                var row = acc0;
                if (r == 1u) {
                    row = acc1;
                } else if (r == 2u) {
                    row = acc2;
                } else if (r == 3u) {
                    row = acc3;
                }
                var v = row[s];
                if (p.has_bias != 0u) {
                    v += bias[gj];
                }
                c[c_base + gi * p.n + gj] = v;
            }
        }
    }
}
