//! Encoding and decoding cost of the walking cycle's packets.
use criterion::{Criterion, criterion_group, criterion_main};
use servo_ctl::{Decoder, protocol};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let ids: Vec<u8> = (1..=18).collect();
    let data: Vec<[u8; 2]> = (0..18u16).map(|i| (2048 + i).to_le_bytes()).collect();
    let entries: Vec<(u8, &[u8])> = ids.iter().zip(&data).map(|(&i, d)| (i, &d[..])).collect();
    c.bench_function("encode sync_write 18x2", |b| {
        b.iter(|| protocol::sync_write(0x2A, 2, black_box(&entries)).unwrap())
    });
    let mut stream = Vec::new();
    for &id in &ids {
        stream.extend_from_slice(&protocol::status(id, 0, &[0x00, 0x08, 0x10, 0x00, 0x20, 0x00]).unwrap());
    }
    c.bench_function("decode 18 status packets (L=6)", |b| {
        b.iter(|| {
            let mut d = Decoder::new();
            d.push(black_box(&stream));
            let mut n = 0;
            while let Some(Ok(_)) = d.next() {
                n += 1;
            }
            assert_eq!(n, 18);
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
