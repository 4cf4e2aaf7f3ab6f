#![no_main]
use libfuzzer_sys::fuzz_target;

// The input is split on 0x00 into the six tables, in this order.
const TABLES: [&str; 6] = ["sample", "sample_data", "calibrated_sensor", "sensor", "ego_pose", "scene"];

fuzz_target!(|data: &[u8]| {
    let root = std::env::temp_dir().join(format!("powerbev-fuzz-nusc-{}", std::process::id()));
    let meta = root.join("v1.0-mini");
    let _ = std::fs::create_dir_all(&meta);
    let mut parts = data.split(|b| *b == 0);
    for t in TABLES {
        let _ = std::fs::write(meta.join(format!("{t}.json")), parts.next().unwrap_or(b"[]"));
    }
    if let Ok(n) = powerbev::io::nuscenes::NuScenes::open(&root, "v1.0-mini") {
        if let Ok(v) = n.valid_samples(None, 3) {
            if let Some(s) = v.first() {
                let _ = n.inputs(&powerbev::Config::long(), s);
            }
        }
    }
});
