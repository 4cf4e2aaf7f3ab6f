#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let p = std::env::temp_dir().join(format!("powerbev-fuzz-{}.ckpt", std::process::id()));
    if std::fs::write(&p, data).is_ok() {
        let _ = powerbev::Engine::from_file(&p, None, &candle_core::Device::Cpu);
    }
});
