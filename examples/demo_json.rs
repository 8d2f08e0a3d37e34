//! Dumps what our own reader (`fpvnet::data::hdf5::DemoFile`) sees in a demo file as JSON, so
//! that `scripts/robomimic_check.py` can compare robomimic's `SequenceDataset` against it without
//! trusting h5py: per demo the name, step count, low-dimensional arrays in full, and the CRC-32
//! (IEEE, as Python's `zlib.crc32`) of every step's image, depth and point-cloud bytes
//! (little-endian f32 for floats);
//! plus the `mask/train` and `mask/valid` demo names and the raw `env_args`.
//!
//! `cargo run --release --features fpvnet/sim --example demo_json -- FILE.hdf5 OUT.json`

#[cfg(feature = "sim")]
fn main() -> anyhow::Result<()> {
    use anyhow::{bail, Context};
    use fpvnet::data::hdf5::DemoFile;
    use serde_json::{json, Value};

    fn crc32(bytes: impl IntoIterator<Item = u8>) -> String {
        let mut c: u32 = !0;
        for b in bytes {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
            }
        }
        format!("{:08x}", !c)
    }
    fn f32_rows(v: &[f32], width: usize) -> Vec<String> {
        v.chunks(width.max(1)).map(|r| crc32(r.iter().flat_map(|x| x.to_le_bytes()))).collect()
    }

    let args: Vec<String> = std::env::args().skip(1).collect();
    let [file, out] = args.as_slice() else {
        bail!("usage: demo_json FILE.hdf5 OUT.json (got {} arguments)", args.len());
    };
    let f = DemoFile::open(std::path::Path::new(file))?;
    let mut demos = Vec::new();
    for i in 0..f.len() {
        let ep = f.read_demo(i).with_context(|| format!("{file} demo {i}"))?;
        let (t, px) = (ep.len(), ep.height * ep.width);
        let mut obs = serde_json::Map::new();
        obs.insert("robot0_eef_pos".into(), json!(ep.eef_pos.chunks(3).collect::<Vec<_>>()));
        obs.insert("robot0_eef_quat".into(), json!(ep.eef_quat.chunks(4).collect::<Vec<_>>()));
        obs.insert("robot0_gripper_qpos".into(), json!(ep.gripper_qpos.chunks(2).collect::<Vec<_>>()));
        obs.insert("robot0_joint_pos".into(), json!(ep.joint_pos.chunks(ep.joint_dim.max(1)).collect::<Vec<_>>()));
        let mut hashes = serde_json::Map::new();
        for (c, cam) in ep.cameras.iter().enumerate() {
            let img: Vec<String> = ep.images[c].chunks(px * 3).map(|r| crc32(r.iter().copied())).collect();
            hashes.insert(format!("{cam}_image"), json!(img));
            if !ep.depths[c].is_empty() {
                hashes.insert(format!("{cam}_depth"), json!(f32_rows(&ep.depths[c], px)));
            }
        }
        if ep.num_points > 0 {
            hashes.insert("point_cloud".into(), json!(f32_rows(&ep.point_cloud, ep.num_points * 6)));
        }
        demos.push(json!({
            "name": f.demo_names()[i],
            "num_samples": t,
            "actions": ep.actions.chunks(7).collect::<Vec<_>>(),
            "rewards": ep.rewards,
            "dones": ep.dones.iter().map(|&d| d as i64).collect::<Vec<_>>(),
            "obs": Value::Object(obs),
            "hashes": Value::Object(hashes),
        }));
    }
    let names = |key: &str| -> anyhow::Result<Value> {
        Ok(match f.mask(key)? {
            Some(ids) => json!(ids.iter().map(|&i| f.demo_names()[i].clone()).collect::<Vec<_>>()),
            None => Value::Null,
        })
    };
    let doc = json!({
        "file": file,
        "env_args": f.env_args_json()?,
        "mask": {"train": names("train")?, "valid": names("valid")?},
        "demos": demos,
    });
    let tmp = format!("{out}.partial");
    std::fs::write(&tmp, serde_json::to_string(&doc)?).with_context(|| format!("writing {tmp}"))?;
    std::fs::rename(&tmp, out).with_context(|| format!("renaming {tmp} to {out}"))?;
    eprintln!("{out}: {} demos", f.len());
    Ok(())
}

#[cfg(not(feature = "sim"))]
fn main() {
    eprintln!("demo_json reads HDF5 files: build it with --features fpvnet/sim");
    std::process::exit(2);
}
