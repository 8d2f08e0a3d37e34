// 2-D convolution (NCHW, groups = 1, zero padding) as an implicit GEMM:
// Y[o, n] = sum_k W[o, k] * patches[k, n], n = (image, oy, ox) over the whole batch, k = (c, ki, kj).
// Each 16x16 workgroup computes a 64 (output channels) x 64 (output pixels) tile, 4x4 per thread,
// staging 16-deep slices of the weights and of the gathered input patches in workgroup memory.
// Every load and store is bounds-checked, so any shape works. CPU twin: src/backend/cpu/conv2d/ (mod.rs dispatches).

struct Params {
    b: u32,
    c: u32,
    h: u32,
    w: u32,
    o: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    ho: u32,
    wo: u32,
    has_bias: u32,
    // Total output pixels (b * ho * wo), first pixel of this dispatch, GEMM depth (c * kh * kw).
    n_total: u32,
    n_offset: u32,
    k_total: u32,
    _pad: u32,
}

const BM: u32 = CONV2D_TILE;
const BN: u32 = CONV2D_TILE;
const BK: u32 = 16u;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> wt: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

// [BK][BM] weights and [BK][BN] patches of the current depth slice.
var<workgroup> a_tile: array<f32, 1024>;
var<workgroup> b_tile: array<f32, 1024>;
// The slice's 16 depth indices decoded once per workgroup (integer division is the expensive
// part of the gather): input channel offset c * h * w, and the tap's row and column.
var<workgroup> k_off: array<u32, 16>;
var<workgroup> k_ky: array<i32, 16>;
var<workgroup> k_kx: array<i32, 16>;

@compute @workgroup_size(16, 16, 1)
fn conv2d(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(local_invocation_index) lid: u32,
          @builtin(workgroup_id) wg: vec3<u32>) {
    let n0 = p.n_offset + wg.x * BN;
    let m0 = wg.y * BM;
    let npix = p.ho * p.wo;
    let khw = p.kh * p.kw;

    // The patch column this thread gathers is the same for every depth slice: decode it once.
    let bn = lid % BN;
    let bk0 = lid / BN;
    let n = n0 + bn;
    let n_ok = n < p.n_total;
    let img = n / npix;
    let pix = n % npix;
    let iy0 = i32((pix / p.wo) * p.stride) - i32(p.pad);
    let ix0 = i32((pix % p.wo) * p.stride) - i32(p.pad);
    let xbase = img * p.c * p.h * p.w;
    // Weight loads: consecutive threads read consecutive k of one output channel row.
    let ak = lid % BK;
    let am0 = lid / BK;

    // Channel row i of this thread's 4x4 block is acc_i (pixels in the lanes): named vec4s stay
    // in registers, where an indexed private array would spill to memory.
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var k0 = 0u; k0 < p.k_total; k0 += BK) {
        if (lid < BK) {
            let k = k0 + lid;
            let r = k % khw;
            k_off[lid] = (k / khw) * p.h * p.w;
            k_ky[lid] = i32(r / p.kw);
            k_kx[lid] = i32(r % p.kw);
        }
        workgroupBarrier();
        for (var i = 0u; i < 4u; i++) {
            let kk = bk0 + 4u * i;
            let k = k0 + kk;
            var v = 0.0;
            if (n_ok && k < p.k_total) {
                let iy = iy0 + k_ky[kk];
                let ix = ix0 + k_kx[kk];
                if (iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w)) {
                    v = x[xbase + k_off[kk] + u32(iy) * p.w + u32(ix)];
                }
            }
            b_tile[kk * BN + bn] = v;

            let am = am0 + 16u * i;
            let m = m0 + am;
            let ka = k0 + ak;
            var wv = 0.0;
            if (m < p.o && ka < p.k_total) {
                wv = wt[m * p.k_total + ka];
            }
            a_tile[ak * BM + am] = wv;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < BK; kk++) {
            let ao = kk * BM + lid3.y;
            let bo = kk * BN + lid3.x;
            let bv = vec4<f32>(b_tile[bo], b_tile[bo + 16u], b_tile[bo + 32u], b_tile[bo + 48u]);
            acc0 = fma(vec4<f32>(a_tile[ao]), bv, acc0);
            acc1 = fma(vec4<f32>(a_tile[ao + 16u]), bv, acc1);
            acc2 = fma(vec4<f32>(a_tile[ao + 32u]), bv, acc2);
            acc3 = fma(vec4<f32>(a_tile[ao + 48u]), bv, acc3);
        }
        workgroupBarrier();
    }

    for (var i = 0u; i < 4u; i++) {
        let m = m0 + lid3.y + 16u * i;
        if (m >= p.o) {
            continue;
        }
        var row = acc0;
        if (i == 1u) {
            row = acc1;
        } else if (i == 2u) {
            row = acc2;
        } else if (i == 3u) {
            row = acc3;
        }
        if (p.has_bias != 0u) {
            row += vec4<f32>(bias[m]);
        }
        for (var j = 0u; j < 4u; j++) {
            let nn = n0 + lid3.x + 16u * j;
            if (nn < p.n_total) {
                y[((nn / npix) * p.o + m) * npix + nn % npix] = row[j];
            }
        }
    }
}
