//! The decoder on arbitrary bytes, pushed in arbitrary chunks: it must never panic, never grow past its bound, and
//! never yield a frame whose checksum is wrong.
#![no_main]

use libfuzzer_sys::fuzz_target;
use servo_ctl::Decoder;
use servo_ctl::protocol::checksum;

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
                    let len = (f.params.len() + 2) as u8;
                    let p = servo_ctl::protocol::encode(f.id, f.code, &f.params).expect("a decoded frame re-encodes");
                    assert_eq!(p[p.len() - 1], checksum(f.id, len, f.code, &f.params));
                    assert_ne!(f.id, 0xFF);
                }
            }
            assert!(d.pending() <= servo_ctl::decoder::BUFFER);
        }
    }
});
