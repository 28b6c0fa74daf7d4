//! The decoder on arbitrary bytes, pushed in arbitrary chunks: it must never panic, never grow past its bound, and
//! every frame it yields must be a correctly checksummed packet that really is in the input.
#![no_main]

use libfuzzer_sys::fuzz_target;
use servo_ctl::Decoder;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk, bytes)) = data.split_first() else { return };
    let chunk = (chunk as usize % 64) + 1;
    let mut d = Decoder::new();
    if chunk % 3 == 0 {
        d.set_max_len(chunk as u8);
    }
    for piece in bytes.chunks(chunk) {
        let mut rest = piece;
        while !rest.is_empty() {
            let n = d.push(rest);
            rest = &rest[n..];
            while let Some(ev) = d.next() {
                if let Ok(f) = ev {
                    // Rebuild the packet with an independently computed checksum; it must occur in the input.
                    let len = (f.params.len() + 2) as u8;
                    let sum = f.params.iter().fold(f.id as u32 + len as u32 + f.code as u32, |a, &b| a + b as u32);
                    let mut pkt = vec![0xFF, 0xFF, f.id, len, f.code];
                    pkt.extend_from_slice(&f.params);
                    pkt.push(!(sum as u8));
                    assert!(bytes.windows(pkt.len()).any(|w| w == pkt.as_slice()), "frame not in the input");
                    assert_ne!(f.id, 0xFF);
                }
            }
            assert!(d.pending() <= servo_ctl::decoder::BUFFER);
        }
    }
});
