// Workgroup tree reductions, joined in front of a family's source (src/backend/gpu/prelude.rs).
// The family declares `const WG: u32`, its workgroup size (a power of two); every invocation of
// the workgroup must call these in uniform control flow. Each returns the result to every
// invocation and ends with a barrier, so a second reduction may follow at once.

var<workgroup> red: array<f32, WG>;

// Sum of `v` over the workgroup.
fn workgroup_sum(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    // everyone reads red[0] before the next reduction overwrites it
    workgroupBarrier();
    return r;
}

// Maximum of `v` over the workgroup.
fn workgroup_max(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] = max(red[lid], red[lid + s]);
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}
