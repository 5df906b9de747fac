#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| relform_fuzz::remote_messages(data));
