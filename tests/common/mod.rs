//! Fixtures shared by the integration tests (`mod common;` in each test file).
#![allow(dead_code)]

use fpvnet::data::Episode;

/// Deterministic values in [-scale, scale] (xorshift), the same for a given seed.
pub fn rand(n: usize, seed: u64, scale: f32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            scale * (((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0)
        })
        .collect()
}

/// Two short episodes with 3 views of 32x32 and 80-point clouds.
pub fn episodes() -> Vec<Episode> {
    let cams: Vec<String> = ["left_agentview", "right_agentview", "eye_in_hand"].iter().map(|s| s.to_string()).collect();
    (0..2)
        .map(|e| {
            let mut ep = Episode::new(&cams, 32, 32);
            ep.num_points = 80;
            ep.joint_dim = 7;
            ep.state_dim = 3;
            for t in 0..6 {
                let f = (e * 10 + t) as f32;
                ep.actions.extend([0.1 * f, -0.05, 0.0, 0.0, 0.01 * f, 0.0, if t > 2 { 1.0 } else { -1.0 }]);
                for c in 0..3 {
                    ep.images[c].extend((0..32 * 32 * 3).map(|i| ((i + t * 7 + c) % 251) as u8));
                    ep.depths[c].extend(std::iter::repeat(1.0).take(32 * 32));
                }
                ep.point_cloud.extend((0..80 * 6).map(|i| ((i * 37 + t) % 97) as f32 / 97.0 - 0.5));
                ep.eef_pos.extend([0.1 * t as f32, 0.0, 0.9]);
                ep.eef_quat.extend([1.0, 0.0, 0.0, 0.0]);
                ep.gripper_qpos.extend([0.02, -0.02]);
                ep.joint_pos.extend([0.0; 7]);
                ep.states.extend([0.0; 3]);
                ep.rewards.push(0.0);
                ep.dones.push(t == 5);
            }
            ep.lang = if e == 0 { "open the left drawer".into() } else { "close the left drawer".into() };
            ep
        })
        .collect()
}

/// The default text encoder, or `None` (skip) when it is missing and neither `REQUIRE_MODEL=1`
/// nor `CI` asks for a failure.
pub fn text() -> Option<fpvnet::text::TextEncoder> {
    match fpvnet::text::TextEncoder::load_default() {
        Ok(t) => Some(t),
        Err(e) => {
            if std::env::var("REQUIRE_MODEL").as_deref() == Ok("1") || std::env::var("CI").is_ok() {
                panic!("the text model is required here: {e}");
            }
            eprintln!("skipping: {e}");
            None
        }
    }
}
