#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| relform_fuzz::drive_lines(data));
