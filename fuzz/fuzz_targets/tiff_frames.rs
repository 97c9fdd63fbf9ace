//! Fuzz the TIFF decoding used by uploads: `tiff::read_stack_bytes_with_limits` (calibration stacks,
//! job probes), frame counting, and the session batch decoder for `Content-Type: image/tiff`.
#![no_main]

use ckm::io::tiff::{self, ReadLimits};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // Small limits keep each run fast and bound what a malicious header may make the decoder allocate.
    let limits = ReadLimits {
        max_width: 512,
        max_height: 512,
        max_frames: 64,
        ..ReadLimits::default()
    };
    let _ = tiff::read_stack_bytes_with_limits(data, &limits);
    let _ = tiff::count_frames_in(&mut std::io::Cursor::new(data), &limits);
    let _ = tiff::stack_info_bytes(data);
    let _ = ckm::service::decode_frame_batch("image/tiff", None, None, None, data, limits);
});
