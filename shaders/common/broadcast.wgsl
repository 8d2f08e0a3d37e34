// Broadcasting binary ops (elementwise forward and backward), joined in front of a family's source
// (src/backend/gpu/prelude.rs): the uniform both families bind as `bp` (one Rust struct,
// backend::gpu::elementwise::BinaryParams) and the walk from an output index to its two operands.

struct BinaryParams {
    op: u32,
    n: u32,
    rank: u32,
    side: u32,    // the backward kernels' operand; unused by the forward
    // Output shape, and the strides of each input in elements (0 on broadcast axes), MAX_RANK slots each.
    shape: array<vec4<u32>, MAX_RANK / 4u>,
    sa: array<vec4<u32>, MAX_RANK / 4u>,
    sb: array<vec4<u32>, MAX_RANK / 4u>,
}

// The element offsets (lhs, rhs) that output element `i` reads; the family declares
// `var<uniform> bp: BinaryParams`.
fn broadcast_offsets(i: u32) -> vec2<u32> {
    var rem = i;
    var ia = 0u;
    var ib = 0u;
    for (var d = i32(bp.rank) - 1; d >= 0; d = d - 1) {
        let du = u32(d);
        let extent = bp.shape[du / 4u][du % 4u];
        let c = rem % extent;
        rem = rem / extent;
        ia = ia + c * bp.sa[du / 4u][du % 4u];
        ib = ib + c * bp.sb[du / 4u][du % 4u];
    }
    return vec2<u32>(ia, ib);
}
