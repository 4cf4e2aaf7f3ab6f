#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = powerbev::Engine::from_bytes(data, None, &candle_core::Device::Cpu);
    let _ = powerbev::tensors::TensorFile::from_bytes(data, "fuzz");
});
