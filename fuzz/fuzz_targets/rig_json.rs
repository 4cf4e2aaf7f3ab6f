#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = std::env::temp_dir().join(format!("powerbev-fuzz-rig-{}.json", std::process::id()));
    if std::fs::write(&p, data).is_ok() {
        if let Ok((rig, dir)) = powerbev::io::rig::Rig::read(&p) {
            let _ = rig.inputs(&powerbev::Config::long(), &dir);
        }
    }
});
