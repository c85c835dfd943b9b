//! Times the fused selective scan at one shape, with the Mamba block's bias, softplus, skip
//! and gate: `cargo run --release --example scan_timing -- BATCH DIM LEN STATE`.

use std::time::Instant;

use bevflow::scan::{scan_backward, scan_forward, ScanInputs, ScanShape};

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let [batch, dim, len, state] = args[..] else {
        eprintln!("usage: scan_timing BATCH DIM LEN STATE");
        return;
    };
    let shape = ScanShape {
        batch,
        dim,
        len,
        state,
        groups: 1,
    };
    let values = |n: usize, scale: f32| -> Vec<f32> {
        (0..n)
            .map(|i| ((i * 7919 % 1000) as f32 / 1000.0 - 0.5) * scale)
            .collect()
    };
    let u = values(batch * dim * len, 2.0);
    let delta = values(batch * dim * len, 4.0);
    let a: Vec<f32> = values(dim * state, 2.0)
        .iter()
        .map(|a| -a.abs() - 0.1)
        .collect();
    let b = values(batch * len * state, 2.0);
    let (d_skip, bias) = (values(dim, 1.0), values(dim, 1.0));
    let plain = ScanInputs::new(shape, &u, &delta, &a, &b, &b);
    let inputs = ScanInputs {
        d_skip: Some(&d_skip),
        z: Some(&u),
        delta_bias: Some(&bias),
        softplus: true,
        ..plain
    };
    // PLAIN=1: the recurrence alone (step sizes as given, no skip, no gate)
    let inputs = if std::env::var_os("PLAIN").is_some() {
        plain
    } else {
        inputs
    };
    let mut y = vec![0.0; batch * dim * len];
    let work = (batch * dim * len * state) as f64;
    for _ in 0..3 {
        let started = Instant::now();
        scan_forward(&inputs, false, &mut y, None).expect("valid shape");
        let forward = started.elapsed().as_secs_f64();
        let started = Instant::now();
        let grads = scan_backward(&inputs, &y, None, false).expect("valid shape");
        let backward = started.elapsed().as_secs_f64();
        println!(
            "forward {:.2} ms ({:.2} ns per state-step), backward {:.2} ms ({:.2} ns), grad A[0] {}",
            forward * 1e3,
            forward / work * 1e9,
            backward * 1e3,
            backward / work * 1e9,
            grads.a[0]
        );
    }
}
