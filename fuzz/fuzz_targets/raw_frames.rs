//! Fuzz the raw little-endian u16 frame decoding of `POST /v1/sessions/{id}/frames`
//! (`Content-Type: application/octet-stream` with `?width=&height=&count=`): the first bytes choose the
//! query values (including unparsable ones), the rest is the body.
#![no_main]

use ckm::io::tiff::ReadLimits;
use libfuzzer_sys::fuzz_target;

fn text(b: u8, v: usize) -> Option<String> {
    match b % 8 {
        0 => None,
        1 => Some(String::new()),
        2 => Some(format!("-{v}")),
        3 => Some(format!("{v}x")),
        4 => Some(format!(" {v} ")),
        5 => Some(u64::MAX.to_string() + "0"),
        _ => Some(v.to_string()),
    }
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 6 {
        return;
    }
    let limits = ReadLimits {
        max_width: 256,
        max_height: 256,
        max_frames: 64,
        ..ReadLimits::default()
    };
    let w = usize::from(data[0]) % 40;
    let h = usize::from(data[1]) % 40;
    let c = usize::from(data[2]) % 10;
    let (wq, hq, cq) = (text(data[3], w), text(data[4], h), text(data[5], c));
    let body = &data[6..];
    if let Ok(frames) = ckm::service::decode_frame_batch(
        "application/octet-stream",
        wq.as_deref(),
        hq.as_deref(),
        cq.as_deref(),
        body,
        limits,
    ) {
        // A successful decode must account for every byte, frame by frame, in order.
        let w = frames[0].ncols();
        let h = frames[0].nrows();
        assert_eq!(frames.len() * w * h * 2, body.len());
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.dim(), (h, w));
            let off = k * w * h * 2;
            let first = u16::from_le_bytes([body[off], body[off + 1]]);
            assert_eq!(f[[0, 0]], f32::from(first));
        }
    }
});
