//! Property tests of the codec: every instruction round-trips; random and mutated byte streams never panic and never
//! yield a frame with a bad checksum; frames survive arbitrary garbage around them.

use proptest::prelude::*;
use servo_ctl::protocol::{self, Instruction};
use servo_ctl::{Decoder, Frame};

fn drain(d: &mut Decoder, bytes: &[u8], frames: &mut Vec<Frame>) {
    let mut rest = bytes;
    loop {
        let n = d.push(rest);
        rest = &rest[n..];
        while let Some(ev) = d.next() {
            if let Ok(f) = ev {
                frames.push(f);
            }
        }
        if rest.is_empty() {
            break;
        }
    }
}

/// The packet a frame stands for, with an independently computed checksum.
fn packet_of(f: &Frame) -> Vec<u8> {
    let len = (f.params.len() + 2) as u8;
    let sum = f.params.iter().fold(f.id as u32 + len as u32 + f.code as u32, |a, &b| a + b as u32);
    let mut p = vec![0xFF, 0xFF, f.id, len, f.code];
    p.extend_from_slice(&f.params);
    p.push(!(sum as u8));
    p
}

/// A yielded frame must be a correctly checksummed packet that really occurs in the input.
fn genuine(f: &Frame, input: &[u8]) -> bool {
    let p = packet_of(f);
    f.id != 0xFF && input.windows(p.len()).any(|w| w == p.as_slice())
}

fn any_packet() -> impl Strategy<Value = Vec<u8>> {
    let id = prop_oneof![0u8..=252, Just(0xFE)];
    (id, prop::sample::select(Instruction::ALL.to_vec()), prop::collection::vec(any::<u8>(), 0..40), 1u8..=18, 1u8..=12)
        .prop_map(|(id, instr, data, n, l)| {
            let ids: Vec<u8> = (1..=n).collect();
            let d: Vec<u8> = (0..l).collect();
            let entries: Vec<(u8, &[u8])> = ids.iter().map(|&i| (i, &d[..])).collect();
            let unicast = if id == 0xFE { 1 } else { id };
            let r = match instr {
                Instruction::Ping => protocol::ping(id),
                Instruction::Read => protocol::read(unicast, data.first().copied().unwrap_or(0x38), l),
                Instruction::Write => protocol::write(id, 0x2A, if data.is_empty() { &[1] } else { &data }),
                Instruction::RegWrite => protocol::reg_write(id, 0x2A, if data.is_empty() { &[1] } else { &data }),
                Instruction::Action => protocol::action(id),
                Instruction::Restore => protocol::restore(id),
                Instruction::Reboot => protocol::reboot(id),
                Instruction::Reset => protocol::reset(id),
                Instruction::SyncRead => protocol::sync_read(0x38, l, &ids),
                Instruction::SyncWrite => protocol::sync_write(0x2A, l, &entries),
            };
            r.unwrap().to_vec()
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_nor_yield_bad_frames(bytes in prop::collection::vec(any::<u8>(), 0..2000)) {
        let mut d = Decoder::new();
        let mut frames = Vec::new();
        drain(&mut d, &bytes, &mut frames);
        for f in &frames {
            prop_assert!(genuine(f, &bytes));
        }
    }

    #[test]
    fn ff_heavy_streams(bytes in prop::collection::vec(prop_oneof![Just(0xFFu8), Just(0xFE), any::<u8>()], 0..1000)) {
        let mut d = Decoder::new();
        d.set_max_len(8);
        let mut frames = Vec::new();
        drain(&mut d, &bytes, &mut frames);
        for f in &frames {
            prop_assert!(genuine(f, &bytes));
            prop_assert!(f.params.len() <= 6);
        }
    }

    #[test]
    fn every_instruction_roundtrips_inside_garbage(
        pre in prop::collection::vec(0u8..0xFF, 0..50),
        pkt in any_packet(),
        post in prop::collection::vec(any::<u8>(), 0..50),
    ) {
        // Garbage before the packet holds no 0xFF (so it cannot start a competing header); the packet must come out.
        let mut stream = pre.clone();
        stream.extend_from_slice(&pkt);
        stream.extend_from_slice(&post);
        let mut d = Decoder::new();
        let mut frames = Vec::new();
        drain(&mut d, &stream, &mut frames);
        let got = frames.first().expect("the packet is decoded");
        prop_assert_eq!(protocol::encode(got.id, got.code, &got.params).unwrap().to_vec(), pkt);
    }

    #[test]
    fn mutated_packets_never_yield_bad_frames(pkt in any_packet(), pos in any::<prop::sample::Index>(), flip in 1u8..=255) {
        let mut m = pkt.clone();
        let i = pos.index(m.len());
        m[i] ^= flip;
        let mut d = Decoder::new();
        let mut frames = Vec::new();
        drain(&mut d, &m, &mut frames);
        for f in &frames {
            prop_assert!(genuine(f, &m));
        }
    }

    #[test]
    fn chunking_does_not_matter(pkts in prop::collection::vec(any_packet(), 1..6), cut in 1usize..17) {
        let stream: Vec<u8> = pkts.concat();
        let mut whole = Vec::new();
        drain(&mut Decoder::new(), &stream, &mut whole);
        let mut d = Decoder::new();
        let mut pieces = Vec::new();
        for c in stream.chunks(cut) {
            drain(&mut d, c, &mut pieces);
        }
        prop_assert_eq!(whole.len(), pkts.len());
        prop_assert_eq!(whole, pieces);
    }
}
