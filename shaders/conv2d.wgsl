// 2-D convolution (NCHW, groups = 1, zero padding) as an implicit GEMM:
// Y[o, n] = sum_k W[o, k] * patches[k, n], n = (image, oy, ox) over the whole batch, k = (c, ki, kj).
// Each 16x16 workgroup computes a 64 (output channels) x 64 (output pixels) tile, 4x4 per thread,
// staging 16-deep slices of the weights and of the gathered input patches in workgroup memory.
// Every load and store is bounds-checked, so any shape works. CPU twin: src/backend/cpu/conv2d.rs.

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

const BM: u32 = 64u;
const BN: u32 = 64u;
const BK: u32 = 16u;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> wt: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

// [BK][BM] weights and [BK][BN] patches of the current depth slice.
var<workgroup> a_tile: array<f32, 1024>;
var<workgroup> b_tile: array<f32, 1024>;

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

    var acc: array<array<f32, 4>, 4>;
    for (var k0 = 0u; k0 < p.k_total; k0 += BK) {
        for (var i = 0u; i < 4u; i++) {
            let kk = bk0 + 4u * i;
            let k = k0 + kk;
            var v = 0.0;
            if (n_ok && k < p.k_total) {
                let ci = k / khw;
                let r = k % khw;
                let iy = iy0 + i32(r / p.kw);
                let ix = ix0 + i32(r % p.kw);
                if (iy >= 0 && iy < i32(p.h) && ix >= 0 && ix < i32(p.w)) {
                    v = x[xbase + (ci * p.h + u32(iy)) * p.w + u32(ix)];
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
            var av: array<f32, 4>;
            var bv: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                av[i] = a_tile[kk * BM + lid3.y + 16u * i];
                bv[i] = b_tile[kk * BN + lid3.x + 16u * i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i][j] = fma(av[i], bv[j], acc[i][j]);
                }
            }
        }
        workgroupBarrier();
    }

    for (var i = 0u; i < 4u; i++) {
        let m = m0 + lid3.y + 16u * i;
        if (m >= p.o) {
            continue;
        }
        var bval = 0.0;
        if (p.has_bias != 0u) {
            bval = bias[m];
        }
        for (var j = 0u; j < 4u; j++) {
            let nn = n0 + lid3.x + 16u * j;
            if (nn < p.n_total) {
                y[((nn / npix) * p.o + m) * npix + nn % npix] = acc[i][j] + bval;
            }
        }
    }
}
