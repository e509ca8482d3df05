#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    specfuse_u3v::fuzzing::usbip_urb(data);
});
