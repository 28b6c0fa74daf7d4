//! `cargo bench -p gait`: time per control tick of the gait generator (preview control, swing feet, COM iteration,
//! leg IK, multibody ZMP). Goal ≤ 50 µs a tick on a desktop core, so a Raspberry Pi 4B runs 100 Hz with room to spare.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use gait::{GaitConfig, GaitGenerator, GaitKind};

fn bench(c: &mut Criterion) {
    let model = kinematics::default_model().expect("shipped model");
    for kind in [GaitKind::Preview, GaitKind::Baseline] {
        let mut cfg = GaitConfig::default();
        cfg.walk.gait = kind;
        let fresh = GaitGenerator::new(&model, &cfg).expect("default gait is valid");
        let mut g = fresh.clone();
        c.bench_function(&format!("gait tick ({kind:?})"), |b| {
            b.iter(|| match g.next_tick() {
                Ok(Some(t)) => black_box(t),
                _ => {
                    g = fresh.clone();
                    black_box(g.next_tick().ok().flatten().expect("a tick"))
                }
            })
        });
    }
    c.bench_function("gait generator build (DARE + dry run)", |b| {
        b.iter(|| GaitGenerator::new(&model, black_box(&GaitConfig::default())).expect("valid"))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
