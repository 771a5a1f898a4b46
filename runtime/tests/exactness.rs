//! Exactness: the interleaved training pass equals separate per-chunk passes;
//! cached generation equals recomputation; the likelihood of a generated
//! sequence equals the log-probs seen while generating; head gradients match
//! finite differences. Every shipped spec's layout, on small random models
//! with dropout off and the AdaLN gates randomised.
//!
//! The backend is `ARPC_TEST_BACKEND` (`flex` by default; `ndarray` with the
//! `ndarray` feature).
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::heads::{self, HeadKind};
use arpc_runtime::model::int_tensor;
use arpc_runtime::sample::Rng;
use arpc_runtime::synthetic::{random_contexts, random_values};
use arpc_runtime::{GenerateOptions, InitOptions, Policy, ProgramPlan};
use burn::prelude::*;
use common::*;

fn device() -> Device {
    let name = std::env::var("ARPC_TEST_BACKEND").unwrap_or_else(|_| "flex".into());
    arpc_runtime::device::by_name(&name).expect("backend")
}

const OPTS: InitOptions = InitOptions::PROBE;

/// burn's device generator is process-wide, and every test here seeds it
/// and draws its weights and contexts from it, so every test runs alone:
/// with two at once, one's draws interleave with the other's, and a test's
/// weights change from run to run. (They shared the generator once: on some
/// interleavings the engine's greedy pixel and burn's fell on either side
/// of a near-tie, and the comparison of those pixels, exact by design,
/// failed.) Each test holds this lock from its first draw to its end.
static DEVICE_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn alone() -> std::sync::MutexGuard<'static, ()> {
    DEVICE_RNG.lock().unwrap_or_else(|e| e.into_inner())
}

fn small_policies() -> Vec<(String, Policy)> {
    let device = device();
    shipped_specs()
        .into_iter()
        .map(|(name, ir)| {
            device.seed(7);
            let p = Policy::new(&shrink(&ir, 16), &OPTS, &device)
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            (name, p)
        })
        .collect()
}

fn rows(t: Tensor<3>, idx: &[usize]) -> Vec<f32> {
    let device = t.device();
    let i = int_tensor(idx, &device);
    data(t.select(1, i))
}

#[test]
fn interleaved_training_equals_per_chunk_passes() {
    let _rng = alone();
    let device = device();
    let mut checked = 0;
    for (name, p) in small_policies() {
        for prog in 0..p.ir.programs.len() {
            let plan = p.plan(prog).unwrap();
            let mut rng = Rng::new(1);
            let values = random_values(&p, &plan, 2, &mut rng, &device);
            let ctx = random_contexts(&p, 2, &device);
            let pass = p.train_pass(&plan, values.clone(), &ctx, false).unwrap();
            // the pass the loss runs, without the real rows no empty token needs
            let hat = p.train_hat(&plan, values.clone(), &ctx, false).unwrap();
            let d = max_rel_diff(&data(hat), &data(pass.hat.clone()));
            assert!(
                d <= 1e-5,
                "{name}/{}: the pruned pass differs from the full one by {d:e}",
                plan.name
            );
            let live = plan.live_real();
            if name == "pusht" {
                // the 16 actions of the last chunk feed no empty token
                assert_eq!(live.len(), plan.length - 16, "{live:?}");
            }
            let chunks = plan.chunks.iter().copied().max().unwrap_or(0);
            for c in 0..=chunks {
                let (out, prefix, cur) =
                    p.chunk_pass(&plan, values.clone(), &ctx, c, false).unwrap();
                let s = prefix.len();
                let got_prefix = rows(out.clone(), &(0..s).collect::<Vec<_>>());
                let got_chunk = rows(out, &(s..s + cur.len()).collect::<Vec<_>>());
                let d1 = max_rel_diff(&got_prefix, &rows(pass.star.clone(), &prefix));
                let d2 = max_rel_diff(&got_chunk, &rows(pass.hat.clone(), &cur));
                assert!(
                    d1 <= 1e-5 && d2 <= 1e-5,
                    "{name}/{}: chunk {c}: prefix rows differ by {d1:e}, chunk rows by {d2:e}",
                    plan.name
                );
                checked += 1;
            }
        }
    }
    assert!(checked > 20, "only {checked} chunks checked");
}

fn prompt_of(plan: &ProgramPlan, values: &Tensor<3>) -> Tensor<3> {
    // keep only the control tokens' values
    let device = values.device();
    let [b, l, d] = values.dims();
    let keep: Vec<f32> = (0..b)
        .flat_map(|_| {
            (0..l).flat_map(|i| std::iter::repeat_n(if plan.control[i] { 1.0 } else { 0.0 }, d))
        })
        .collect();
    values.clone() * Tensor::<3>::from_data(TensorData::new(keep, [b, l, d]), &device)
}

#[test]
fn cached_generation_equals_recomputation_and_likelihood_matches() {
    let _rng = alone();
    let device = device();
    for (name, p) in small_policies() {
        for prog in 0..p.ir.programs.len() {
            let plan = p.plan(prog).unwrap();
            let mut rng = Rng::new(2);
            let values = random_values(&p, &plan, 2, &mut rng, &device);
            let ctx = random_contexts(&p, 2, &device);
            let prompt = prompt_of(&plan, &values);
            for seed in [None, Some(11)] {
                let run = |no_cache| {
                    p.generate(
                        &plan,
                        prompt.clone(),
                        &ctx,
                        &GenerateOptions {
                            seed,
                            no_cache,
                            ..GenerateOptions::default()
                        },
                    )
                    .unwrap()
                };
                let cached = run(false);
                let full = run(true);
                assert_eq!(cached.passes, full.passes);
                let (a, b) = (data(cached.values.clone()), data(full.values.clone()));
                let d = max_rel_diff(&a, &b);
                assert!(
                    d <= 1e-4,
                    "{name}/{}: cached and recomputed generation differ by {d:e} ({seed:?})",
                    plan.name
                );
                // likelihood of the generated sequence = Σ of the log-probs seen while generating
                let ll = data_n(
                    p.log_likelihood(&plan, cached.values.clone(), &ctx)
                        .unwrap(),
                );
                let lp = data_n(cached.log_probs.clone().unwrap());
                // positions with a non-zero generation log-prob were generated
                for (i, (x, y)) in ll.iter().zip(&lp).enumerate() {
                    let pos = i % plan.length;
                    if plan.generated[pos] {
                        assert!(
                            (x - y).abs() <= 2e-3 * y.abs().max(1.0),
                            "{name}/{}: position {pos}: likelihood {x} vs generation {y} ({seed:?})",
                            plan.name
                        );
                    }
                }
                let total_ll: f32 = ll.iter().sum();
                let total_lp: f32 = lp.iter().sum();
                assert!(
                    total_ll.is_finite()
                        && (total_ll - total_lp).abs() <= 1e-2 * total_lp.abs().max(1.0)
                );
            }
        }
    }
}

/// The small Push-T policy of [`small_policies`].
fn small_pusht() -> Policy {
    small_policies()
        .into_iter()
        .find(|(n, _)| n == "pusht")
        .unwrap()
        .1
}

/// The small Push-T policy, its CPU engine and main program, and a prompt
/// (control tokens of random values) with random contexts at `batch`.
fn small_pusht_prompt(
    batch: usize,
    seed: u64,
) -> (
    Policy,
    arpc_runtime::CpuEngine,
    ProgramPlan,
    Tensor<3>,
    arpc_runtime::Contexts,
) {
    let device = device();
    let p = small_pusht();
    let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
    let plan = p.plan(0).unwrap();
    let values = random_values(&p, &plan, batch, &mut Rng::new(seed), &device);
    let ctx = random_contexts(&p, batch, &device);
    let prompt = prompt_of(&plan, &values);
    (p, engine, plan, prompt, ctx)
}

/// The CPU engine generates what burn does: the same passes, values to
/// 1e-4 and log-probabilities to 1e-3.
fn assert_engine_matches_burn(
    label: &str,
    p: &Policy,
    engine: &arpc_runtime::CpuEngine,
    plan: &ProgramPlan,
    prompt: &Tensor<3>,
    ctx: &arpc_runtime::Contexts,
    opts: &GenerateOptions,
) {
    let want = p.generate(plan, prompt.clone(), ctx, opts).unwrap();
    let got = engine.generate(p, plan, prompt.clone(), ctx, opts).unwrap();
    assert_eq!(got.passes, want.passes, "{label}");
    let dv = max_rel_diff(&data(got.values), &data(want.values));
    let dl = match (got.log_probs, want.log_probs) {
        (Some(g), Some(w)) => max_rel_diff(&data_n(g), &data_n(w)),
        (None, None) if opts.values_only => 0.0,
        _ => panic!("{label}: log-probabilities given against values_only ({opts:?})"),
    };
    assert!(
        dv <= 1e-4 && dl <= 1e-3,
        "{label}: the CPU engine differs from burn by {dv:e} (values), {dl:e} (log-probs) ({opts:?})"
    );
}

#[test]
fn cpu_engine_generation_equals_burn() {
    let _rng = alone();
    let device = device();
    let mut checked = 0;
    // three threads: a heatmap head splits its token rows into three groups
    // (each with its own batch rows of a context map)
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    for (name, p) in small_policies() {
        let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
        // gemm's kernels throughout, as on a CPU without AVX2 and FMA (the
        // engine's own kernels, AVX2's and AVX-512's, give the same values
        // bit for bit: engine/gemm.rs tests them)
        let unpacked = arpc_runtime::CpuEngine::unpacked(&p).unwrap();
        for prog in 0..p.ir.programs.len() {
            let plan = p.plan(prog).unwrap();
            let mut rng = Rng::new(4);
            let values = random_values(&p, &plan, 2, &mut rng, &device);
            let ctx = random_contexts(&p, 2, &device);
            let prompt = prompt_of(&plan, &values);
            // the first generated position given (prefix conditioning), or none
            let first: Vec<usize> = (0..plan.length)
                .filter(|&i| plan.generated[i])
                .take(1)
                .collect();
            // values only: greedy heatmap heads search for their pixel
            // (engine/peak.rs), against burn's whole heatmaps
            for (seed, no_cache, given, values_only) in [
                (None, false, vec![], false),
                (Some(11), false, vec![], false),
                (None, true, vec![], false),
                (Some(5), false, first.clone(), false),
                (None, false, vec![], true),
                (None, false, first, true),
                (Some(11), false, vec![], true),
            ] {
                let opts = GenerateOptions {
                    seed,
                    no_cache,
                    given,
                    values_only,
                    limits: Vec::new(),
                };
                let label = format!("{name}/{}", plan.name);
                pool.install(|| {
                    assert_engine_matches_burn(&label, &p, &engine, &plan, &prompt, &ctx, &opts)
                });
                if opts.seed.is_none() && !opts.no_cache && opts.given.is_empty() {
                    let label = format!("{label} (unpacked)");
                    pool.install(|| {
                        assert_engine_matches_burn(
                            &label, &p, &unpacked, &plan, &prompt, &ctx, &opts,
                        )
                    });
                }
                checked += 1;
            }
        }
    }
    assert!(checked >= 70, "{checked}");
}

/// Rollouts generate from several threads at once with one engine (`arpc
/// eval --threads`): their split passes share rayon's pool (every worker
/// takes its broadcast jobs in one order, so two passes never wait on each
/// other's halves) and give what one thread alone gives.
/// Boxes that bind on a small random policy, per generated position, in
/// model units: part of a GMM value's line around its means, the middle of
/// a bin range, a pixel window off the centre. `None` for discrete classes.
fn binding_limits(p: &Policy, plan: &ProgramPlan) -> Vec<Option<Vec<(f64, f64)>>> {
    use arpc_compiler::spec::TokenKind;
    (0..plan.length)
        .map(|i| {
            if !plan.generated[i] {
                return None;
            }
            let ts = p.spec.token(plan.types[i]).unwrap();
            let part = |(lo, hi): (f64, f64)| (lo + 0.3 * (hi - lo), lo + 0.65 * (hi - lo));
            match (HeadKind::of(ts).unwrap(), &ts.kind) {
                (HeadKind::Gmm { d, .. }, _) => Some(vec![(-0.2, 0.35); d]),
                (HeadKind::Heatmap { h, w, .. }, _) => Some(vec![
                    part((0.0, w as f64 - 1.0)),
                    part((0.0, h as f64 - 1.0)),
                ]),
                (HeadKind::Classes { .. }, TokenKind::Bins { ranges, .. }) => {
                    Some(ranges.iter().map(|&r| part(r)).collect())
                }
                (HeadKind::Classes { .. }, TokenKind::Continuous { range, .. }) => {
                    Some(vec![part(range.unwrap_or((-1.0, 1.0))); ts.dim])
                }
                _ => None,
            }
        })
        .collect()
}

#[test]
fn constrained_generation_stays_inside_its_limits_and_scores_itself() {
    let _rng = alone();
    let device = device();
    let mut bound_somewhere = 0;
    for (name, p) in small_policies() {
        let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
        for prog in 0..p.ir.programs.len() {
            let plan = p.plan(prog).unwrap();
            let label = format!("{name}/{}", plan.name);
            let limits = binding_limits(&p, &plan);
            let mut rng = Rng::new(9);
            let values = random_values(&p, &plan, 2, &mut rng, &device);
            let ctx = random_contexts(&p, 2, &device);
            let prompt = prompt_of(&plan, &values);
            let d = p.spec.value_width;
            for seed in [None, Some(3)] {
                let opts = GenerateOptions {
                    seed,
                    limits: limits.clone(),
                    ..GenerateOptions::default()
                };
                let free = p
                    .generate(
                        &plan,
                        prompt.clone(),
                        &ctx,
                        &GenerateOptions {
                            seed,
                            ..GenerateOptions::default()
                        },
                    )
                    .unwrap();
                let got = p.generate(&plan, prompt.clone(), &ctx, &opts).unwrap();
                let (fv, gv) = (data(free.values), data(got.values.clone()));
                let outside = |v: &[f32], row: usize, pos: usize| {
                    limits[pos].as_ref().is_some_and(|bx| {
                        bx.iter().enumerate().any(|(j, &(lo, hi))| {
                            let x = f64::from(v[(row * plan.length + pos) * d + j]);
                            x < lo - 1e-5 || x > hi + 1e-5
                        })
                    })
                };
                for row in 0..2 {
                    for pos in 0..plan.length {
                        assert!(
                            !outside(&gv, row, pos),
                            "{label}: position {pos} drawn outside its limits ({seed:?})"
                        );
                        bound_somewhere += usize::from(outside(&fv, row, pos));
                    }
                }
                // the engine draws the same inside the box. (Greedy pixels
                // are compared for lying inside only: a random small map's
                // plateaus tie inside a box to rounding, and the two
                // implementations round apart.)
                if seed.is_some() {
                    assert_engine_matches_burn(&label, &p, &engine, &plan, &prompt, &ctx, &opts);
                } else {
                    let e = data(
                        engine
                            .generate(&p, &plan, prompt.clone(), &ctx, &opts)
                            .unwrap()
                            .values,
                    );
                    for row in 0..2 {
                        for pos in 0..plan.length {
                            assert!(
                                !outside(&e, row, pos),
                                "{label}: the engine drew position {pos} outside"
                            );
                        }
                    }
                }
                // scoring under the same limits gives the draws' log-probs
                let ll = data_n(
                    p.log_likelihood_within(&plan, got.values.clone(), &ctx, &limits)
                        .unwrap(),
                );
                let lp = data_n(got.log_probs.unwrap());
                for (i, (x, y)) in ll.iter().zip(&lp).enumerate() {
                    let pos = i % plan.length;
                    if plan.generated[pos] {
                        assert!(
                            x.is_finite() && (x - y).abs() <= 2e-3 * y.abs().max(1.0),
                            "{label}: position {pos}: likelihood {x} vs generation {y} ({seed:?})"
                        );
                    }
                }
            }
        }
    }
    // unconstrained draws leave the boxes (so the boxes bind)
    assert!(bound_somewhere > 0);
}

#[test]
fn concurrent_generations_share_the_pool() {
    let _rng = alone();
    let (p, engine, plan, prompt, ctx) = small_pusht_prompt(1, 21);
    let opts = GenerateOptions::default();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    let alone = data(
        pool.install(|| engine.generate(&p, &plan, prompt.clone(), &ctx, &opts))
            .unwrap()
            .values,
    );
    let results: Vec<Vec<Vec<f32>>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..3)
            .map(|_| {
                s.spawn(|| {
                    (0..20)
                        .map(|_| {
                            let g = pool
                                .install(|| engine.generate(&p, &plan, prompt.clone(), &ctx, &opts))
                                .unwrap();
                            data(g.values)
                        })
                        .collect()
                })
            })
            .collect();
        workers.into_iter().map(|w| w.join().unwrap()).collect()
    });
    for r in results.iter().flatten() {
        assert_eq!(r, &alone, "a concurrent generation differs");
    }
}

/// ALOHA's paper order at 256 wide: its passes of two rows a batch entry
/// against 256 x 1536 weights run on two threads, each computing half of
/// every product's columns (`PassThreads::ColumnHalves`), which gives what
/// one thread gives, bit for bit, greedy and seeded, with and without the
/// cache, and with other generations sharing the threads. The split needs
/// the weights packed for the engine's kernels, which `CpuEngine::new`
/// does wherever the CPU has AVX2 and FMA.
#[test]
fn passes_sharing_their_columns_equal_one_thread() {
    let _rng = alone();
    let device = device();
    device.seed(3);
    let p = Policy::new(&shrink(&shipped_spec("aloha_paper"), 256), &OPTS, &device).unwrap();
    let engine = arpc_runtime::CpuEngine::new(&p).unwrap();
    let plan = p.plan(0).unwrap();
    let values = random_values(&p, &plan, 2, &mut Rng::new(8), &device);
    let ctx = random_contexts(&p, 2, &device);
    let prompt = prompt_of(&plan, &values);
    let pool = |n| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
    };
    let (one, two) = (pool(1), pool(2));
    let unpacked = arpc_runtime::CpuEngine::unpacked(&p).unwrap();
    assert_ne!(
        two.install(|| unpacked.pass_threads(4)),
        arpc_runtime::PassThreads::ColumnHalves,
        "the column split needs packed weights"
    );
    assert_eq!(
        one.install(|| engine.pass_threads(4)),
        arpc_runtime::PassThreads::One
    );
    // the engine packs its weights (which the split needs) on x86-64 with
    // AVX2 and FMA, as on CI's machines
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        assert_eq!(
            two.install(|| engine.pass_threads(4)),
            arpc_runtime::PassThreads::ColumnHalves
        );
    }
    for (seed, no_cache, values_only) in [
        (None, false, false),
        (Some(6), false, false),
        (None, true, false),
        (None, false, true),
    ] {
        let opts = GenerateOptions {
            seed,
            no_cache,
            values_only,
            ..GenerateOptions::default()
        };
        let run = |pool: &rayon::ThreadPool| {
            let g = pool
                .install(|| engine.generate(&p, &plan, prompt.clone(), &ctx, &opts))
                .unwrap();
            (data(g.values), g.log_probs.map(data_n))
        };
        assert!(run(&one) == run(&two), "{opts:?}");
    }
    // three generations at once on the two threads: each pass's halves wait
    // for each other, never for another pass's
    let opts = GenerateOptions::default();
    let alone = data(
        engine
            .generate(&p, &plan, prompt.clone(), &ctx, &opts)
            .unwrap()
            .values,
    );
    std::thread::scope(|s| {
        let workers: Vec<_> = (0..3)
            .map(|_| {
                s.spawn(|| {
                    two.install(|| engine.generate(&p, &plan, prompt.clone(), &ctx, &opts))
                        .unwrap()
                })
            })
            .collect();
        for w in workers {
            assert!(
                data(w.join().unwrap().values) == alone,
                "a concurrent generation differs"
            );
        }
    });
}

/// The engine's heatmap heads fold a learned map into their first
/// convolutions (the test above covers batch 2, a few rows per group);
/// here Push-T's 4 plan tokens at batch 8: 32 rows, many to each thread's
/// group, spanning several batch entries.
#[test]
fn cpu_engine_folded_heatmap_equals_burn() {
    let _rng = alone();
    let (p, engine, plan, prompt, ctx) = small_pusht_prompt(8, 9);
    for (seed, values_only) in [(None, false), (Some(3), false), (None, true)] {
        let opts = GenerateOptions {
            seed,
            values_only,
            ..GenerateOptions::default()
        };
        assert_engine_matches_burn("pusht, batch 8", &p, &engine, &plan, &prompt, &ctx, &opts);
    }
}

/// Every float parameter's gradient in `grads`, by parameter order.
struct GradsOf<'a>(
    &'a burn::optim::GradientsParams,
    Vec<(usize, Option<Vec<f32>>)>,
);

impl burn::module::ModuleVisitor for GradsOf<'_> {
    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
        let g = self.0.get::<D>(param.id).map(data_n);
        self.1.push((param.val().shape().num_elements(), g));
    }
}

fn grads_of(p: &Policy, g: &burn::optim::GradientsParams) -> Vec<(usize, Option<Vec<f32>>)> {
    let mut v = GradsOf(g, Vec::new());
    burn::module::Module::visit(&p.model, &mut v);
    v.1
}

/// The heads' BatchNorms (in correlation projections).
fn batch_norms(p: &Policy) -> Vec<&burn::nn::BatchNorm> {
    p.model
        .token_predictors
        .iter()
        .filter_map(|tp| tp.corr_proj.as_ref())
        .flat_map(|cp| [&cp.b1, &cp.b4, &cp.b7])
        .collect()
}

/// Each of the heads' BatchNorms' running mean, then its running variance.
fn running_stats(p: &Policy) -> Vec<Vec<f32>> {
    batch_norms(p)
        .into_iter()
        .flat_map(|b| [b.running_mean.value_sync(), b.running_var.value_sync()])
        .map(data_n)
        .collect()
}

/// Sets the running statistics from this thread: the first write and read
/// merge (average) whatever other threads left, the second sets the value.
fn set_running_stats(p: &Policy, stats: &[Vec<f32>]) {
    let device = device();
    for (b, mv) in batch_norms(p).into_iter().zip(stats.chunks_exact(2)) {
        let t =
            |v: &Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [v.len()]), &device);
        for _ in 0..2 {
            b.running_mean.update(t(&mv[0]));
            b.running_var.update(t(&mv[1]));
            b.running_mean.value_sync();
            b.running_var.value_sync();
        }
    }
}

/// Push-T with a correlation projection on its learned-map heads: no
/// shipped spec has one, and there the engine runs token times map (and
/// differentiates the map, a parameter whose gradient the engine test
/// compares) instead of folding the map into the first convolutions.
fn learned_map_with_projection() -> Option<(String, arpc_compiler::ir::Ir)> {
    use arpc_compiler::spec::{FeatureMap, Head};
    let (_, mut ir) = shipped_specs().into_iter().find(|(n, _)| n == "pusht")?;
    let mut changed = false;
    for t in &mut ir.tokens {
        if let Some(h) = &mut t.head
            && let Head::Heatmap {
                map: FeatureMap::Learned { .. },
                corr_dim,
                ..
            } = &mut h.kind
        {
            *corr_dim = 8;
            changed = true;
        }
    }
    changed.then(|| ("pusht (learned map, correlation projection)".into(), ir))
}

/// The CPU engine's hand-written backward of the block stack
/// (`Backprop::Engine`) gives burn's autodiff gradients for every parameter,
/// every shipped spec and program: the same loss, every gradient to 5e-3 of
/// its tensor's largest entry and nine in ten to 1e-4, with the batch split
/// over three threads. Dropout off, AdaLN gates randomised; the state
/// spec's contexts come from its `mlp` encoder, so the contexts' gradients
/// (the surrogate backward) reach the encoder's weights.
#[test]
fn engine_backprop_equals_burn_autodiff() {
    let _rng = alone();
    use arpc_runtime::Backprop;
    let device = device().autodiff();
    let mut checked = 0;
    for (name, ir) in shipped_specs()
        .into_iter()
        .chain(learned_map_with_projection())
    {
        device.seed(3);
        let p = Policy::new(&shrink(&ir, 16), &OPTS, &device).unwrap();
        for prog in 0..p.ir.programs.len() {
            let plan = p.plan(prog).unwrap();
            let mut rng = Rng::new(2);
            let values = random_values(&p, &plan, 3, &mut rng, &device);
            let ctx = random_contexts(&p, 3, &device);
            // each backward consumes the encoders' graph: one encoding per call
            let mut contexts: Box<dyn Fn() -> arpc_runtime::Contexts + '_> =
                Box::new(|| ctx.clone());
            let mut encoded = false;
            if !p.spec.encoders.is_empty()
                && p.spec
                    .encoders
                    .iter()
                    .all(|e| e.kind == arpc_runtime::spec::EncoderKind::Mlp)
            {
                let obs = p
                    .spec
                    .encoders
                    .iter()
                    .map(|e| {
                        let o = Tensor::<3>::random(
                            [3, e.frames, e.in_dim],
                            burn::tensor::Distribution::Normal(0.0, 1.0),
                            &device,
                        );
                        (e.observation.clone(), o)
                    })
                    .collect();
                let (p, ctx) = (&p, ctx.clone());
                contexts = Box::new(move || p.encode(&obs, ctx.clone()).unwrap());
                encoded = true;
            }
            let weights = Tensor::<2>::ones([3, plan.length], &device);
            let before = running_stats(&p);
            let (lb, gb) = p
                .loss_gradients(
                    &plan,
                    values.clone(),
                    &contexts(),
                    Some(weights.clone()),
                    Backprop::Burn,
                )
                .unwrap();
            // the BatchNorms' running statistics as burn's step left them
            let after_burn = running_stats(&p);
            // three threads: the engine splits the batch of 3 into three parts
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(3)
                .build()
                .unwrap();
            let engine_ctx = contexts();
            let (le, ge) = pool.install(|| {
                p.loss_gradients(
                    &plan,
                    values.clone(),
                    &engine_ctx,
                    Some(weights),
                    Backprop::Engine,
                )
                .unwrap()
            });
            let label = format!("{name}/{}", plan.name);
            // back to where they were, and the engine's step whose
            // statistics are compared on this thread: burn's running
            // statistics keep one value per thread until a read on that
            // thread (the pooled step above left its own)
            set_running_stats(&p, &before);
            p.loss_gradients(
                &plan,
                values.clone(),
                &contexts(),
                Some(Tensor::<2>::ones([3, plan.length], &device)),
                Backprop::Engine,
            )
            .unwrap();
            let after_engine = running_stats(&p);
            assert_eq!(after_burn.len(), after_engine.len());
            for (i, (want, got)) in after_burn.iter().zip(&after_engine).enumerate() {
                let d = max_rel_diff(got, want);
                assert!(
                    d <= 1e-4,
                    "{label}: running statistic {i} differs from burn's by {d:e}"
                );
            }
            if name.starts_with("aloha") {
                assert!(!after_engine.is_empty(), "{label}: no BatchNorm");
                assert!(
                    after_engine.iter().zip(&before).any(|(a, b)| a != b),
                    "{label}: a step left the running statistics as they were"
                );
            }
            let (lb, le) = (lb.total.into_scalar::<f32>(), le.total.into_scalar::<f32>());
            assert!(
                (lb - le).abs() <= 1e-5 * lb.abs().max(1.0),
                "{label}: loss {le} against burn's {lb}"
            );
            let (want, got) = (grads_of(&p, &gb), grads_of(&p, &ge));
            assert_eq!(want.len(), got.len());
            let (mut with_grads, mut tight) = (0, 0);
            for (i, ((len, w), (_, g))) in want.iter().zip(&got).enumerate() {
                match (w, g) {
                    (Some(w), Some(g)) => {
                        let scale = w.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-4);
                        let d =
                            w.iter().zip(g).fold(0f32, |m, (a, b)| m.max((a - b).abs())) / scale;
                        assert!(
                            d <= 5e-3,
                            "{label}: parameter {i} ({len} values): the engine's gradient differs by {d:e} of its largest entry {scale:e}"
                        );
                        with_grads += 1;
                        if d <= 1e-4 {
                            tight += 1;
                        }
                    }
                    (None, None) => {}
                    (w, _) => panic!(
                        "{label}: parameter {i} ({len} values) has a gradient from {} only",
                        if w.is_some() { "burn" } else { "the engine" }
                    ),
                }
            }
            assert!(with_grads > 10, "{label}: {with_grads} gradients");
            // the two differ by float rounding in the order of their sums;
            // the heatmap heads' smallest weight gradients (the 1-channel
            // convolution's bias: a sum over every pixel of every row, with
            // cancellation) show it most, up to 2e-3 of their largest entry
            assert!(
                tight * 10 >= with_grads * 9,
                "{label}: only {tight} of {with_grads} gradients within 1e-4"
            );
            if encoded {
                // the encoder's first layer is reached through the contexts
                let enc = &p.model.encoders[0].fc1.weight;
                assert!(
                    ge.get::<2>(enc.id).is_some(),
                    "{label}: no encoder gradient"
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 10, "{checked}");
    // without autodiff: an error naming it, from either path
    let p = small_pusht();
    let plan = p.plan(0).unwrap();
    let d = p.model.pos_emb.weight.val().device();
    let values = random_values(&p, &plan, 1, &mut Rng::new(1), &d);
    let ctx = random_contexts(&p, 1, &d);
    for bp in [Backprop::Engine, Backprop::Burn] {
        let e = p
            .loss_gradients(&plan, values.clone(), &ctx, None, bp)
            .unwrap_err()
            .to_string();
        assert!(e.contains("autodiff"), "{e}");
    }
}

/// A smooth model (GMM head, no heatmap ReLUs) with every dropout at 0.5:
/// the engine's gradient, with the masks a seed fixes, against central
/// finite differences of the engine's own loss with the same masks, for
/// weights behind every dropout site (cross-attention, its AdaLN, the
/// self-attention, the MLP).
#[test]
fn engine_backprop_with_dropout_matches_finite_differences() {
    let _rng = alone();
    use arpc_runtime::Backprop;
    use burn::module::Param;
    let spec = "spec fd {
  dataset d: zarr_replay path \"d.zarr\" {
    field state: [5]
    field action: [2]
  }
  observe state: vector[5] frames 2 from data.state
  encoder vision: mlp on state tokens 2 dim 16
  token pos: control continuous[2] embed linear
  token action: continuous[2] embed linear head gmm(2)
  sequence {
    pos x2 chunk 1 from data.action |> window(2)
    action x6 chunk 3 from data.action |> window(6)
  }
  model {
    layers 2 dim 16 heads 2 mlp 32 dropout 0.5
    cross vision adaln
  }
}";
    let device = device().autodiff();
    device.seed(1);
    let opts = InitOptions {
        zero_adaln: false,
        dropout: Some(0.5),
    };
    let p = Policy::new(&compile("fd.arpseq", spec), &opts, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let values = random_values(&p, &plan, 2, &mut Rng::new(3), &device);
    let ctx = random_contexts(&p, 2, &device);
    let loss_at = |q: &Policy, seed: u64| {
        device.seed(seed);
        let (l, _) = q
            .loss_gradients(&plan, values.clone(), &ctx, None, Backprop::Engine)
            .unwrap();
        f64::from(l.total.into_scalar::<f32>())
    };
    // the masks are live: another seed, another loss
    assert!((loss_at(&p, 11) - loss_at(&p, 12)).abs() > 1e-4);
    device.seed(11);
    let (_, grads) = p
        .loss_gradients(&plan, values.clone(), &ctx, None, Backprop::Engine)
        .unwrap();
    type Pick = fn(&mut Policy) -> &mut Param<Tensor<2>>;
    let picks: [(&str, Pick); 5] = [
        ("cross kv", |q| {
            &mut q.model.blocks[0].cond_attn.as_mut().unwrap().kv_attn.weight
        }),
        ("adaln", |q| {
            &mut q.model.blocks[0].adaln_modulation.as_mut().unwrap().weight
        }),
        ("c_attn", |q| &mut q.model.blocks[1].attn.c_attn.weight),
        ("fc1", |q| &mut q.model.blocks[0].mlp.fc1.weight),
        ("fc2", |q| &mut q.model.blocks[1].mlp.fc2.weight),
    ];
    let eps = 1e-2;
    for (name, pick) in picks {
        let mut base = p.clone();
        let param = pick(&mut base).clone();
        let g = data_n(grads.get::<2>(param.id).unwrap());
        let w = data_n(param.val());
        let dims = param.val().dims();
        for e in [0, w.len() / 2, w.len() - 1] {
            let mut f = [0.0; 2];
            for (k, sign) in [1.0f32, -1.0].into_iter().enumerate() {
                let mut q = p.clone();
                let mut wv = w.clone();
                wv[e] += sign * eps;
                *pick(&mut q) =
                    Param::from_tensor(Tensor::<2>::from_data(TensorData::new(wv, dims), &device));
                f[k] = loss_at(&q, 11);
            }
            let fd = (f[0] - f[1]) / (2.0 * f64::from(eps));
            let got = f64::from(g[e]);
            assert!(
                (fd - got).abs() <= 1e-3 + 3e-2 * got.abs(),
                "{name}[{e}]: the engine's gradient {got:e}, finite differences {fd:e}"
            );
        }
    }
}

#[test]
fn prefix_conditioned_generation_keeps_the_given_tokens() {
    let _rng = alone();
    let device = device();
    let p = small_pusht();
    let plan = p.plan(0).unwrap();
    let mut rng = Rng::new(3);
    let values = random_values(&p, &plan, 2, &mut rng, &device);
    let ctx = random_contexts(&p, 2, &device);
    // give the plan tokens (human guidance): no pass for their chunk, actions follow them
    let given: Vec<usize> = (0..plan.length)
        .filter(|&i| !plan.control[i] && p.spec.tokens[plan.types[i]].name == "plan")
        .collect();
    let mut prompt = prompt_of(&plan, &values);
    let gi = int_tensor(&given, &device);
    prompt = prompt.select_assign(
        1,
        gi.clone(),
        values.clone().select(1, gi.clone()),
        burn::tensor::IndexingUpdateOp::Add,
    );
    let g = p
        .generate(
            &plan,
            prompt,
            &ctx,
            &GenerateOptions {
                given: given.clone(),
                ..GenerateOptions::default()
            },
        )
        .unwrap();
    assert_eq!(
        g.passes,
        plan.steps.iter().filter(|s| !s.insert).count() - 1
    );
    assert_eq!(rows(g.values.clone(), &given), rows(values.clone(), &given));
    // a different guidance changes the actions
    let free = p
        .generate(
            &plan,
            prompt_of(&plan, &values),
            &ctx,
            &GenerateOptions::default(),
        )
        .unwrap();
    let acts: Vec<usize> = (0..plan.length)
        .filter(|&i| p.spec.tokens[plan.types[i]].name == "action")
        .collect();
    assert_ne!(rows(g.values, &acts), rows(free.values, &acts));
}

/// Central finite differences of a head loss against autodiff.
#[test]
fn head_loss_gradients_match_finite_differences() {
    let _rng = alone();
    let device = device().autodiff();
    let cases: Vec<(HeadKind, usize, Vec<f32>)> = vec![
        (
            HeadKind::Gmm {
                k: 1,
                d: 2,
                low_var_eval: false,
            },
            4,
            vec![0.3, -0.2, 0.1, 0.4],
        ),
        (
            HeadKind::Gmm {
                k: 3,
                d: 2,
                low_var_eval: false,
            },
            15,
            vec![0.3, -0.2],
        ),
        (HeadKind::Classes { sizes: vec![4, 3] }, 7, vec![2.0, 1.0]),
        (
            HeadKind::Heatmap {
                h: 3,
                w: 4,
                sigma: 1.0,
            },
            12,
            vec![1.0, 2.0],
        ),
    ];
    for (kind, out, target) in cases {
        let n = 2;
        let mut rng = Rng::new(5);
        let raw_v: Vec<f32> = (0..n * out).map(|_| 0.5 * rng.normal()).collect();
        let d = target.len();
        let tg: Vec<f32> = (0..n).flat_map(|_| target.clone()).collect();
        let tgt = Tensor::<2>::from_data(TensorData::new(tg.clone(), [n, d]), &device);
        let raw = Tensor::<2>::from_data(TensorData::new(raw_v.clone(), [n, out]), &device)
            .require_grad();
        let loss = heads::loss(&kind, raw.clone(), tgt.clone(), None).unwrap();
        let grads = loss.backward();
        let g = data_n(raw.grad(&grads).unwrap());
        let f = |v: Vec<f32>| -> f64 {
            let r = Tensor::<2>::from_data(TensorData::new(v, [n, out]), &device);
            f64::from(data_n(heads::loss(&kind, r, tgt.clone(), None).unwrap())[0])
        };
        for i in 0..n * out {
            let h = 1e-2f32;
            let mut a = raw_v.clone();
            a[i] += h;
            let mut b = raw_v.clone();
            b[i] -= h;
            let fd = (f(a) - f(b)) / (2.0 * f64::from(h));
            let err = (fd - f64::from(g[i])).abs();
            assert!(
                err <= 2e-3 + 2e-2 * fd.abs(),
                "{kind:?}: d/draw[{i}] autodiff {} vs {fd}",
                g[i]
            );
        }
    }
}

/// The loss's gradient with respect to a context map (ALOHA's `vision`
/// map, which its heatmap heads multiply by their tokens and project
/// through BatchNorms in training mode): with the heads on the CPU engine
/// (`Policy::loss_on_engine_heads`, the engine step's heads) it equals
/// burn's autodiff through burn's heads at every entry, and burn's matches
/// finite differences at the entries of largest gradient. The gradient an
/// encoder producing the map receives.
#[test]
fn context_map_gradient_matches_burn_and_finite_differences() {
    let _rng = alone();
    let device = device().autodiff();
    device.seed(9);
    let p = Policy::new(&shrink(&shipped_spec("aloha"), 16), &OPTS, &device).unwrap();
    let plan = p.plan(0).unwrap();
    let values = random_values(&p, &plan, 2, &mut Rng::new(4), &device);
    let mut ctx = random_contexts(&p, 2, &device);
    let name =
        p.ir.contexts
            .iter()
            .find(|c| c.map.is_some())
            .map(|c| c.name.clone())
            .unwrap();
    let dims = ctx.maps[&name].dims();
    let map_v = data_n(ctx.maps[&name].clone());
    // the loss (heads on the engine or in burn) at map values `v`, and the
    // map's gradient when asked
    let mut loss_at = |v: Vec<f32>, engine: bool, grad: bool| {
        let t = Tensor::<4>::from_data(TensorData::new(v, dims), &device);
        let t = if grad { t.require_grad() } else { t };
        ctx.maps.insert(name.clone(), t.clone());
        let loss = if engine {
            p.loss_on_engine_heads(&plan, values.clone(), None, &ctx, None, true)
        } else {
            p.loss(&plan, values.clone(), None, &ctx, None, true)
        }
        .unwrap()
        .total;
        let value = f64::from(data_n(loss.clone())[0]);
        let g = grad.then(|| data_n(t.grad(&loss.backward()).expect("the loss reads the map")));
        (value, g)
    };
    let (lb, gb) = loss_at(map_v.clone(), false, true);
    let (le, ge) = loss_at(map_v.clone(), true, true);
    let (gb, ge) = (gb.unwrap(), ge.unwrap());
    assert!(
        (lb - le).abs() <= 1e-5 * lb.abs().max(1.0),
        "loss {le} against {lb}"
    );
    let largest = gb.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(largest > 1e-6, "a zero map gradient");
    let worst = gb
        .iter()
        .zip(&ge)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(
        worst <= 1e-3 * largest,
        "the engine heads' map gradient differs from burn's by {worst:e} of {largest:e}"
    );
    let mut order: Vec<usize> = (0..gb.len()).collect();
    order.sort_by(|&a, &b| gb[b].abs().total_cmp(&gb[a].abs()));
    let h = 5e-2f32;
    for &i in &order[..4] {
        let mut at = |delta: f32| {
            let mut v = map_v.clone();
            v[i] += delta;
            loss_at(v, false, false).0
        };
        let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
        let err = (fd - f64::from(gb[i])).abs();
        assert!(
            err <= 5e-2 * f64::from(largest) + 5e-2 * fd.abs(),
            "map entry {i}: autodiff {} against finite differences {fd}",
            gb[i]
        );
    }
}
