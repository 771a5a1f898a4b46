//! Runtime figures at the paper's shapes, CPU backend (flex):
//! - one training step (forward, backward, AdamW): the CPU engine's
//!   backprop (`Backprop::Engine`, what `arpc train` runs) against burn's
//!   autodiff, and in burn attention interleaving versus naive per-chunk
//!   passes, on the pusht, pusht_flat and aloha_paper layouts (and the
//!   released aloha layout);
//! - generation at batch 1 with versus without the KV cache, every spec, and
//!   the CPU engine (`arpc_runtime::engine`) against burn;
//! - the heatmap heads' 3 x 3 convolutions by Winograd's algorithm against
//!   the im2col product, at the shipped specs' shapes;
//! - Push-T's image encoder (ResNet-18), forward: the engine's, which a
//!   decision runs, against burn's, at one decision's and at a 50-episode
//!   evaluation's batch.
//!
//! It first names the machine and measures its large matrix products' rate
//! and the rate a batch-1 pass reads weights at, and ends with the issue's
//! figures (the reference's times, the targets) beside the engine's, each
//! also as a share of a product rate, which compares across machines, and
//! for a generation the least time its layers' work (the compiler's count)
//! takes at this machine's two rates. Ratios are measured in one run.
//!
//! `cargo bench -p arpc-runtime --bench runtime`; `ARPC_BENCH_QUICK=1` runs
//! one iteration of each, `ARPC_BENCH_ONLY=train|gen|conv|encoder|machine` one part,
//! `ARPC_BENCH_SPECS=pusht,aloha` those specs.
#![allow(
    clippy::print_stdout,
    clippy::unwrap_used,
    clippy::expect_used,
    reason = "a benchmark binary"
)]

use arpc_runtime::sample::Rng;
use arpc_runtime::synthetic::{random_contexts, random_values};
use arpc_runtime::{Backprop, CpuEngine, GenerateOptions, InitOptions, Policy};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use std::path::Path;

fn load(name: &str) -> arpc_compiler::ir::Ir {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../specs/{name}.arpseq"));
    arpc_compiler::compile_file(&path).expect("the benchmarked specs compile")
}

use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<F: FnMut()>(iters: usize, f: F) -> f64 {
    timings(iters, f).0
}

/// The median and the fastest of `iters` runs after a warm-up.
fn timings<F: FnMut()>(iters: usize, mut f: F) -> (f64, f64) {
    f(); // warm-up
    let v: Vec<f64> = (0..iters)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    let fastest = v.iter().copied().fold(f64::INFINITY, f64::min);
    (median(v), fastest)
}

/// The medians of `runs` run in turn, `iters` times each after a warm-up
/// of each: a comparison that the machine's slow stretches reach alike.
fn in_turn<const N: usize>(iters: usize, runs: [&dyn Fn(); N]) -> [f64; N] {
    for r in runs {
        r();
    }
    let mut times: [Vec<f64>; N] = std::array::from_fn(|_| Vec::with_capacity(iters));
    for _ in 0..iters {
        for (r, t) in runs.iter().zip(times.iter_mut()) {
            let start = Instant::now();
            r();
            t.push(start.elapsed().as_secs_f64());
        }
    }
    times.map(median)
}

/// One training step: the interleaved pass the loss runs (dead real rows
/// dropped), the full interleaved pass, and naive per-chunk passes.
fn train_step_time(name: &str, program: usize, batch: usize, iters: usize) -> [f64; 4] {
    let device = Device::flex().autodiff();
    let ir = load(name);
    let policy = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let plan = policy.plan(program).unwrap();
    let v = random_values(&policy, &plan, batch, &mut Rng::new(1), &device);
    let ctx = random_contexts(&policy, batch, &device);
    let mut out = [0.0; 4];
    for (k, out) in out.iter_mut().enumerate() {
        let mut p = policy.clone();
        let mut optim = AdamWConfig::new().init();
        // the engine's column (the one the targets are about) is the median
        // of three steps: one step on this shared machine varies by 10-20 %
        let iters = if k == 0 { iters.max(3) } else { iters };
        *out = time(iters, || {
            let grads = if k == 0 {
                // what `arpc train` runs on the CPU
                p.loss_gradients(&plan, v.clone(), &ctx, None, Backprop::Engine)
                    .unwrap()
                    .1
            } else {
                let loss = match k {
                    1 => p.loss(&plan, v.clone(), None, &ctx, None, true),
                    2 => p
                        .train_pass(&plan, v.clone(), &ctx, true)
                        .and_then(|pass| p.loss_from_pass(&plan, &pass, v.clone(), &ctx, None)),
                    _ => p.loss_naive(&plan, v.clone(), &ctx, true),
                }
                .unwrap();
                GradientsParams::from_grads(loss.total.backward(), &p.model)
            };
            p.model = optim.step(1e-4, p.model.clone(), grads);
        });
    }
    out
}

/// Batch-1 generation, greedy: the CPU engine with log-probabilities and
/// without them (values only: its heatmap heads search for their pixel),
/// burn with the KV cache, burn recomputing (medians), the engine's fastest
/// run with log-probabilities, the passes, and values only, run in turn,
/// on [`CpuEngine::new`] and on gemm's kernels alone
/// ([`CpuEngine::unpacked`]).
fn generation_time(name: &str, program: usize, iters: usize) -> ([f64; 4], f64, usize, [f64; 2]) {
    let device = Device::flex();
    let ir = load(name);
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let engine = CpuEngine::new(&p).unwrap();
    let unpacked = CpuEngine::unpacked(&p).unwrap();
    let plan = p.plan(program).unwrap();
    let v = random_values(&p, &plan, 1, &mut Rng::new(1), &device);
    let ctx = random_contexts(&p, 1, &device);
    let mut passes = 0;
    let mut out = [0.0; 4];
    let mut fastest = 0.0;
    for (k, out) in out.iter_mut().enumerate() {
        let opts = GenerateOptions {
            no_cache: k == 3,
            values_only: k == 1,
            ..GenerateOptions::default()
        };
        // the engine's batch-1 generation takes milliseconds: the median of
        // many runs
        let iters = if k < 2 { 8 * iters + 1 } else { iters };
        let (median, min) = timings(iters, || {
            let g = if k < 2 {
                engine.generate(&p, &plan, v.clone(), &ctx, &opts)
            } else {
                p.generate(&plan, v.clone(), &ctx, &opts)
            }
            .unwrap();
            passes = g.passes;
        });
        *out = median;
        if k == 0 {
            fastest = min;
        }
    }
    let opts = GenerateOptions {
        values_only: true,
        ..GenerateOptions::default()
    };
    let run = |e: &CpuEngine| {
        e.generate(&p, &plan, v.clone(), &ctx, &opts).unwrap();
    };
    let packing = in_turn(4 * iters + 1, [&|| run(&engine), &|| run(&unpacked)]);
    (out, fastest, passes, packing)
}

/// Random observations (values 0 to 255) of `batch` entries for each of
/// the policy's encoders, by observation name.
fn random_frames(
    p: &Policy,
    batch: usize,
    rng: &mut Rng,
    device: &Device,
) -> std::collections::HashMap<String, Tensor<3>> {
    let mut obs = std::collections::HashMap::new();
    for e in &p.spec.encoders {
        let n = batch * e.frames * e.in_dim;
        let v: Vec<f32> = (0..n).map(|_| 255.0 * rng.uniform() as f32).collect();
        obs.insert(
            e.observation.clone(),
            Tensor::<3>::from_data(TensorData::new(v, [batch, e.frames, e.in_dim]), device),
        );
    }
    obs
}

/// The image encoders' forward pass (Push-T's `resnet18`, 96 x 96 frames
/// cropped to 84), the engine's ([`CpuEngine::encode`], what a decision
/// runs) against burn's ([`Policy::encode`], what training runs), in turn,
/// at batch 1 (one decision: two frames) and at a 50-episode evaluation's
/// batch (100 frames).
fn encoders(iters: usize) {
    println!(
        "\n## image encoder (Push-T's ResNet-18: 96 x 96 frames cropped to 84), forward: the engine against burn, in turn (median of {iters})"
    );
    println!("| batch | frames | CPU engine | burn | engine vs burn |");
    println!("|---|---|---|---|---|");
    let device = Device::flex();
    let ir = load("pusht");
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let engine = CpuEngine::new(&p).unwrap();
    let mut rng = Rng::new(3);
    for batch in [1, 50] {
        let obs = random_frames(&p, batch, &mut rng, &device);
        let frames: usize = p.spec.encoders.iter().map(|e| batch * e.frames).sum();
        let ctx = arpc_runtime::model::Contexts::default;
        let [ours, burns] = in_turn(
            iters,
            [
                &|| {
                    engine.encode(&p, &obs, ctx()).unwrap();
                },
                &|| {
                    // read back, as a decision reads the tokens
                    for t in p.encode(&obs, ctx()).unwrap().tokens.into_values() {
                        t.into_data();
                    }
                },
            ],
        );
        println!(
            "| {batch} | {frames} | {:.1} ms | {:.1} ms | {:.2}x |",
            ours * 1e3,
            burns * 1e3,
            burns / ours
        );
    }
    // a training step's loss and gradients (the optimiser's update aside),
    // the frames encoded on the engine (its backward gives the encoder's
    // gradients) or by burn (its autodiff does), the blocks on the engine
    // either way (`Backprop::Engine`)
    let batch = 32;
    let device = Device::flex().autodiff();
    let p = Policy::new(&ir, &InitOptions::PROBE, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let obs = random_frames(&p, batch, &mut rng, &device);
    let values = random_values(&p, &plan, batch, &mut rng, &device);
    let step = |engine: bool| {
        let ctx = arpc_runtime::model::Contexts::default();
        let ctx = if engine {
            arpc_runtime::engine::encode_for_training(&p, &obs, ctx)
        } else {
            p.encode(&obs, ctx)
        }
        .unwrap();
        p.loss_gradients(&plan, values.clone(), &ctx, None, Backprop::Engine)
            .unwrap();
    };
    let [ours, burns] = in_turn(iters.min(3), [&|| step(true), &|| step(false)]);
    println!(
        "\nA Push-T image training step's loss and gradients at batch {batch} ({} frames), the blocks on the engine: the encoder on the engine {:.2} s, through burn {:.2} s ({:.2}x; median of {})",
        2 * batch,
        ours,
        burns,
        burns / ours,
        iters.min(3)
    );
}

/// The processor's name as Linux gives it, or "unknown".
fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The widest vector instructions the matrix kernels can use here.
fn simd() -> &'static str {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return "AVX-512";
        }
        if std::arch::is_x86_feature_detected!("fma") {
            return "AVX2 + FMA";
        }
    }
    "no AVX2"
}

/// Names the machine and measures what large float32 matrix products run at
/// on it (the median of 5 after a warm-up): burn-flex's and the engine's at
/// 2048 x 2048 x 2048, and the engine's at the shape of an ALOHA step's
/// convex-weights products (24000 x 256 x 9216, three per head, half the
/// step's FLOPs), and the rate at which two rows' product reads 84 MB of
/// weights (a batch-1 pass of few rows through ALOHA's blocks). The
/// issue's targets assume about 300 GFLOP/s: absolute times from two
/// machines compare only through these. Returns the engine's faster
/// product rate, the one [`against`] takes for the machine's, and the
/// reading rate.
fn machine() -> Machine {
    let device = Device::flex();
    let n = 2048;
    let a = Tensor::<2>::random([n, n], burn::tensor::Distribution::Default, &device);
    let b = Tensor::<2>::random([n, n], burn::tensor::Distribution::Default, &device);
    let burn_rate = 2.0 * (n as f64).powi(3)
        / 1e9
        / time(5, || {
            let _ = a.clone().matmul(b.clone()).into_data();
        });
    let rate = |m: usize, k: usize, n: usize| {
        let (a, b) = (vec![0.5f32; m * k], vec![0.25f32; k * n]);
        let s = time(5, || {
            std::hint::black_box(arpc_runtime::engine::product(&a, &b, m, k, n).unwrap());
        });
        2.0 * (m * k * n) as f64 / s / 1e9
    };
    let (square_rate, convex_rate) = (rate(n, n, n), rate(24000, 256, 9216));
    // two rows against 84 MB of weights (ALOHA's four blocks' 21 M): a
    // batch-1 pass of few rows, whose time is reading the weights
    // (its 2 x 2 k n FLOP and its 4 k n bytes of weights are one number, so
    // its GFLOP/s is its GB/s)
    let stream_rate = rate(2, 2048, 10240);
    println!(
        "\n## machine: {} ({}): float32 products at {n} x {n} x {n} run at {burn_rate:.0} GFLOP/s (burn-flex) and {square_rate:.0} GFLOP/s (the engine); at 24000 x 256 x 9216 (ALOHA's convex weights) the engine's run at {convex_rate:.0} GFLOP/s; two rows against 84 MB of weights (a batch-1 pass through ALOHA's blocks) read them at {stream_rate:.1} GB/s",
        cpu_name(),
        simd(),
    );
    Machine {
        rate: square_rate.max(convex_rate),
        stream: stream_rate,
    }
}

/// What [`machine`] measured: the engine's float32 product rate (GFLOP/s)
/// and the rate at which a product of two rows reads its weights (GB/s).
#[derive(Clone, Copy)]
struct Machine {
    rate: f64,
    stream: f64,
}

/// The least time one batch-1 generation of `name`'s first program can take
/// here for the work of its layers alone, from the compiler's count
/// (`Cost::decode_rows`, `decode_macs`, `pass_weights`) and this machine's
/// measured rates: each pass multiplies its rows by every layer weight, at
/// the product rate, but cannot take less than reading those weights once
/// (a pass of few rows is bound by memory, not arithmetic); the rest of the
/// layers' work (attention, the contexts' keys and values) at the product
/// rate. Embeddings, heads and encoders are not counted, so the engine's
/// whole generation takes longer than this.
fn layers_floor(name: &str, m: Machine) -> Option<f64> {
    let ir = load(name);
    let c = &ir.programs.first()?.cost;
    let w = c.pass_weights as f64;
    let (mut t, mut weight_macs) = (0.0, 0.0);
    for &rows in &c.decode_rows {
        let rows = rows as f64;
        weight_macs += rows * w;
        t += (2.0 * rows * w / (m.rate * 1e9)).max(4.0 * w / (m.stream * 1e9));
    }
    Some(t + 2.0 * (c.decode_macs as f64 - weight_macs).max(0.0) / (m.rate * 1e9))
}

/// The heatmap heads' wide 3 x 3 convolutions by Winograd's F(2 x 2,
/// 3 x 3) against the im2col product they ran as before, at the shipped
/// specs' shapes (the median of 5 after a warm-up, both in this run).
fn convolutions() {
    println!(
        "\n## heatmap heads' 3 x 3 convolutions, Winograd F(2 x 2, 3 x 3) against one im2col product (median of 5)"
    );
    println!("| convolution | maps | im2col | Winograd | Winograd vs im2col |");
    println!("|---|---|---|---|---|");
    // (label, maps [n, h, w], channels in and out)
    type Case = (&'static str, (usize, usize, usize), (usize, usize));
    let cases: [Case; 4] = [
        (
            "Push-T hidden, a generation step's 4 plan tokens",
            (4, 12, 12),
            (128, 128),
        ),
        (
            "Push-T hidden, a training step's 512 plan tokens",
            (512, 12, 12),
            (128, 128),
        ),
        ("ALOHA hidden, one guide point", (1, 15, 20), (256, 256)),
        (
            "ALOHA first (both branches), one guide point",
            (1, 15, 20),
            (128, 512),
        ),
    ];
    for (label, (n, h, w), (cin, cout)) in cases {
        let x: Vec<f32> = (0..n * h * w * cin)
            .map(|i| (i % 13) as f32 / 13.0)
            .collect();
        let wt: Vec<f32> = (0..9 * cin * cout)
            .map(|i| (i % 7) as f32 / 7.0 - 0.5)
            .collect();
        let run = |winograd: bool| {
            let conv = arpc_runtime::engine::Convolution3::new(&wt, (cin, cout), winograd).unwrap();
            time(5, || {
                std::hint::black_box(conv.forward(&x, (n, h, w)).unwrap());
            })
        };
        let (direct, wino) = (run(false), run(true));
        println!(
            "| {label}: {cin} -> {cout} | {n} x {h} x {w} | {:.2} ms | {:.2} ms | {:.2}x |",
            direct * 1e3,
            wino * 1e3,
            direct / wino
        );
    }
}

/// What a figure of the issue times.
#[derive(Clone, Copy, PartialEq)]
enum Figure {
    /// A training step of the spec at the benchmark's batch.
    Step(&'static str),
    /// A batch-1 greedy generation of the spec's first program, values
    /// only (as the reference's `generate`, which computes no
    /// log-probability).
    Generation(&'static str),
}

/// The figures: what, which run of the benchmark it is, the
/// reference's time (arp.py on PyTorch CPU, 2 threads, on the machine the
/// issue names) and the target in seconds, and the reference's
/// matrix-product work in GFLOP where the issue gives it (not for the
/// paper's order).
const AGAINST: [(&str, Figure, f64, f64, Option<f64>); 5] = [
    (
        "Push-T training step, batch 128",
        Figure::Step("pusht"),
        4.15,
        2.0,
        Some(84.0 + 167.0),
    ),
    (
        "Push-T generation, batch 1",
        Figure::Generation("pusht"),
        0.032,
        0.006,
        Some(0.57),
    ),
    (
        "ALOHA training step (released layout), batch 8",
        Figure::Step("aloha"),
        11.9,
        6.0,
        Some(458.0 + 924.0),
    ),
    (
        "ALOHA generation (released layout), batch 1",
        Figure::Generation("aloha"),
        0.037,
        0.025,
        Some(5.9),
    ),
    (
        "ALOHA generation (paper order), batch 1",
        Figure::Generation("aloha_paper"),
        0.360,
        0.040,
        None,
    ),
];

/// The engine's figures beside [`AGAINST`]'s, with the reference's work
/// over the engine's time as a rate, and that rate as a share of this
/// machine's measured product rate and the target's as a share of the
/// 300 GFLOP/s the issue assumes (the share compares across machines; the
/// engine does less work than the reference's count in places, so it can
/// pass 100 %); and for a generation, the least time its layers' work
/// takes at this machine's measured rates ([`layers_floor`]).
fn against(measured: &[(Figure, f64)], m: Machine) {
    let machine_rate = m.rate;
    println!(
        "\n## against the reference implementation and the targets (the reference's figures and the 300 GFLOP/s were measured on the issue's machine, not this one)"
    );
    println!(
        "| figure | CPU engine | reference (arp.py) | target | reference's work per engine time | share of this machine's {machine_rate:.0} GFLOP/s | target's share of 300 GFLOP/s | least time for the layers' work here ({machine_rate:.0} GFLOP/s, weights read at {:.1} GB/s) |",
        m.stream
    );
    println!("|---|---|---|---|---|---|---|---|");
    let show = |t: f64| {
        if t < 1.0 {
            format!("{:.1} ms", t * 1e3)
        } else {
            format!("{t:.2} s")
        }
    };
    for &(what, figure, reference, target, gflop) in &AGAINST {
        let Some(t) = measured.iter().find(|(f, _)| *f == figure).map(|(_, t)| t) else {
            continue;
        };
        let rates = match gflop {
            Some(g) => format!(
                "{:.0} GFLOP/s | {:.0} % | {:.0} %",
                g / t,
                100.0 * g / t / machine_rate,
                100.0 * g / target / 300.0
            ),
            None => "(no work count given) | | ".into(),
        };
        let floor = match figure {
            Figure::Generation(name) => layers_floor(name, m).map_or(String::new(), show),
            Figure::Step(_) => String::new(),
        };
        println!(
            "| {what} | {} | {} | {} | {rates} | {floor} |",
            show(*t),
            show(reference),
            show(target),
        );
    }
}

fn main() {
    if !std::env::args().any(|a| a == "--bench") {
        // `cargo test --all-targets` runs this binary without `--bench`: only
        // check that the benchmarked specs build, at full size
        for name in ["pusht", "pusht_flat", "aloha", "aloha_paper"] {
            let ir = load(name);
            Policy::new(&ir, &InitOptions::default(), &Device::flex()).unwrap();
        }
        println!(
            "benchmark specs build; run `cargo bench -p arpc-runtime --bench runtime` for figures"
        );
        return;
    }
    // as `arpc train` runs: glibc tuned so big tensors are not fresh mmaps
    let _ = arpc_runtime::allocator::reexec_with_tuned_malloc();
    let quick = std::env::var("ARPC_BENCH_QUICK").is_ok();
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "default".into());
    println!(
        "arpc runtime benchmark: burn 0.22.1 flex (CPU), {} logical cores, RAYON_NUM_THREADS={threads}, GLIBC_TUNABLES={}, the engine's kernels: {}",
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
        std::env::var("GLIBC_TUNABLES").unwrap_or_else(|_| "unset".into()),
        arpc_runtime::engine::kernels()
    );
    // ARPC_BENCH_ONLY=train|gen|conv|encoder|machine runs one part
    let only = std::env::var("ARPC_BENCH_ONLY").unwrap_or_default();
    let machine = machine();
    if only == "machine" {
        return;
    }
    if only.is_empty() || only == "conv" {
        convolutions();
    }
    if only.is_empty() || only == "encoder" {
        encoders(if quick { 1 } else { 5 });
    }
    if only == "conv" || only == "encoder" {
        return;
    }
    // the engine's figures, as they are measured, for [`AGAINST`]
    let mut measured = Vec::new();
    let train_iters = 1;
    println!(
        "\n## training step (forward + backward + AdamW), after one warm-up step: the engine the median of {} steps, burn {train_iters}",
        train_iters.max(3)
    );
    println!(
        "| layout | batch | CPU engine backprop | burn: interleaved | burn: interleaved, all real rows | burn: naive per-chunk | engine vs burn | interleaved vs naive (burn) | row pruning (burn) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let train_specs: &[(&str, usize)] = if only == "gen" {
        &[]
    } else {
        &[
            ("pusht", 128),
            ("pusht_flat", 128),
            ("aloha_paper", 8),
            ("aloha", 8),
        ]
    };
    // ARPC_BENCH_SPECS=pusht,aloha runs those specs only
    let specs = std::env::var("ARPC_BENCH_SPECS").unwrap_or_default();
    let wanted = |name: &str| specs.is_empty() || specs.split(',').any(|s| s == name);
    for &(name, batch) in train_specs.iter().filter(|(n, _)| wanted(n)) {
        let [engine, inter, full, naive] = train_step_time(name, 0, batch, train_iters);
        measured.push((Figure::Step(name), engine));
        println!(
            "| {name} | {batch} | {engine:.3} s | {inter:.3} s | {full:.3} s | {naive:.3} s | {:.2}x | {:.2}x | {:.2}x |",
            inter / engine,
            naive / inter,
            full / inter
        );
    }
    let gen_iters = if quick { 1 } else { 5 };
    println!(
        "\n## generation at batch 1, median of {} (engine) and {gen_iters} (burn); the engine's fastest run beside its median (this machine's neighbours slow whole stretches of runs)",
        8 * gen_iters + 1
    );
    println!(
        "| spec | passes | CPU engine | CPU engine, fastest | CPU engine, values only | burn, KV cache | burn, recompute | engine vs burn cached | KV cache vs recompute (burn) | values only, in turn: the engine vs gemm's kernels alone |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let gen_specs: &[&str] = if only == "train" {
        &[]
    } else {
        &[
            "pusht",
            "pusht_flat",
            "aloha",
            "aloha_paper",
            "rlbench",
            "nut_screw",
        ]
    };
    for &name in gen_specs.iter().filter(|n| wanted(n)) {
        let ir = load(name);
        for prog in 0..ir.programs.len().min(3) {
            let ([engine, values, cached, full], fastest, passes, [default, gemm]) =
                generation_time(name, prog, gen_iters);
            if prog == 0 {
                measured.push((Figure::Generation(name), values));
            }
            println!(
                "| {name}/{} | {passes} | {:.2} ms | {:.2} ms | {:.2} ms | {:.1} ms | {:.1} ms | {:.1}x | {:.2}x | {:.2} vs {:.2} ms, {:.2}x |",
                ir.programs[prog].name,
                engine * 1e3,
                fastest * 1e3,
                values * 1e3,
                cached * 1e3,
                full * 1e3,
                cached / engine,
                full / cached,
                default * 1e3,
                gemm * 1e3,
                gemm / default,
            );
        }
    }
    against(&measured, machine);
}
