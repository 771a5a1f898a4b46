//! Parity with the reference implementation's fixtures (`../shared/reference`):
//! every size, config and file name is read from the fixture JSON, so other
//! fixtures of the same format (another seed, other widths) pass too.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    reason = "tests fail by panicking"
)]

mod common;

use arpc_runtime::checkpoint::load_reference;
use arpc_runtime::heads::{HeadKind, gmm_split, soft_labels};
use arpc_runtime::model::int_tensor;
use arpc_runtime::{Backprop, GenerateOptions, InitOptions, Policy};
use burn::prelude::*;
use common::*;

const TOL: f32 = 1e-4;

fn policy(fx: &Fixture, device: &Device) -> Policy {
    let mut p = Policy::new(&fx.ir, &InitOptions::default(), device).expect("policy");
    p.model = load_reference(p.model, &fx.weights).unwrap_or_else(|e| panic!("{}: {e}", fx.name));
    p
}

fn targets(fx: &Fixture, device: &Device) -> Tensor<3> {
    // heads whose label comes from a context (RLBench rotations) read it there
    let mut v = fx.values("input.tokens", device);
    let types: Vec<usize> = fx.json["layout"]["type_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    for t in fx.json["config"]["tokens"].as_array().unwrap() {
        let Some(label) = t["predictor_kwargs"]["label_name"].as_str() else {
            continue;
        };
        let key = format!("ctx.{label}");
        if !fx.has(&key) || fx.t(&key).shape.len() != 2 {
            continue;
        }
        let id = t["id"].as_u64().unwrap() as usize;
        let pos: Vec<usize> = (0..types.len()).filter(|&i| types[i] == id).collect();
        let lab = fx.t(&key).to_tensor::<2>(device).unwrap(); // [B, count]
        let [b, c] = lab.dims();
        let idx = int_tensor(&pos, device);
        let old = v.clone().select(1, idx.clone()).narrow(2, 0, 1);
        v = v.slice_assign_column(idx, lab.reshape([b, c, 1]) - old);
    }
    v
}

trait AddColumn {
    fn slice_assign_column(self, idx: Tensor<1, Int>, delta: Tensor<3>) -> Self;
}
impl AddColumn for Tensor<3> {
    fn slice_assign_column(self, idx: Tensor<1, Int>, delta: Tensor<3>) -> Self {
        let [b, c, _] = delta.dims();
        let w = self.dims()[2];
        let delta = if w > 1 {
            Tensor::cat(vec![delta, Tensor::zeros([b, c, w - 1], &self.device())], 2)
        } else {
            delta
        };
        self.select_assign(1, idx, delta, burn::tensor::IndexingUpdateOp::Add)
    }
}

fn weights(fx: &Fixture, device: &Device) -> Option<Tensor<2>> {
    fx.has("input.valid_tk_mask")
        .then(|| fx.t("input.valid_tk_mask").to_tensor::<2>(device).unwrap())
}

#[test]
fn reference_parity_embeddings_and_training_pass() {
    let device = Device::flex();
    let fixtures = Fixture::all();
    assert!(
        fixtures.len() >= 4,
        "expected the reference fixtures in ../shared/reference"
    );
    for fx in &fixtures {
        let p = policy(fx, &device);
        let plan = p.plan(0).unwrap();
        let values = fx.values("input.tokens", &device);
        let ctx = fx.contexts("contexts_compute_loss", &device);
        let all: Vec<usize> = (0..plan.length).collect();
        let star = p.embed_real(&plan, &all, values.clone(), &ctx).unwrap();
        assert_close(fx, "train.embed_star", data(star), TOL);
        let hat = p
            .model
            .embed_empty(&plan.types, &plan.index_in_chunk, &device);
        let b = values.dims()[0];
        assert_close(
            fx,
            "train.embed_hat",
            data(hat.expand([b, plan.length, p.spec.dim])),
            TOL,
        );
        let pass = p.train_pass(&plan, values.clone(), &ctx, false).unwrap();
        assert_close(fx, "train.final_star", data(pass.star.clone()), TOL);
        assert_close(fx, "train.final_hat", data(pass.hat.clone()), TOL);
        // loss terms, as compute_loss returns them
        let tg = targets(fx, &device);
        let loss = p
            .loss_from_pass(&plan, &pass, tg.clone(), &ctx, weights(fx, &device))
            .unwrap();
        let ref_terms = fx.json["losses"]["terms"].as_object().unwrap();
        assert_eq!(loss.terms.len(), ref_terms.len(), "{}: loss terms", fx.name);
        for (key, v) in &loss.terms {
            let (rkey, rv) = ref_terms
                .iter()
                .find(|(k, _)| {
                    ident(k.split('.').next().unwrap()) == key.split('.').next().unwrap()
                })
                .unwrap_or_else(|| panic!("{}: no reference term for `{key}`", fx.name));
            let got = data_n(v.clone())[0];
            let want = rv.as_f64().unwrap() as f32;
            assert!(
                (got - want).abs() <= TOL * want.abs().max(1.0),
                "{}: loss `{rkey}` {got} vs {want}",
                fx.name
            );
        }
        let total = fx.json["losses"]["total_with_caller_reduction"]
            .as_f64()
            .unwrap() as f32;
        let got = data_n(loss.total)[0];
        assert!(
            (got - total).abs() <= TOL * total.abs().max(1.0),
            "{}: total {got} vs {total}",
            fx.name
        );
        // without the padding mask, where the fixture has one
        if fx.has("input.valid_tk_mask") {
            let nomask = p.loss_from_pass(&plan, &pass, tg, &ctx, None).unwrap();
            for (key, v) in &nomask.terms {
                let rk = ref_terms
                    .keys()
                    .find(|k| ident(k.split('.').next().unwrap()) == key.split('.').next().unwrap())
                    .unwrap();
                assert_close(
                    fx,
                    &format!("train_nomask.loss.{rk}"),
                    data_n(v.clone()),
                    TOL,
                );
            }
        }
    }
}

#[test]
fn reference_parity_block_streams() {
    // the per-block inputs/outputs pin the layer maths block by block
    let device = Device::flex();
    for fx in &Fixture::all() {
        let p = policy(fx, &device);
        let plan = p.plan(0).unwrap();
        let values = fx.values("input.tokens", &device);
        let ctx = fx.contexts("contexts_compute_loss", &device);
        let l = plan.length;
        let all: Vec<usize> = (0..l).collect();
        let pos = p.model.positions(&all, &device);
        let b = values.dims()[0];
        let star = p.embed_real(&plan, &all, values, &ctx).unwrap() + pos.clone();
        let hat = (p
            .model
            .embed_empty(&plan.types, &plan.index_in_chunk, &device)
            + pos)
            .expand([b, l, p.spec.dim]);
        let mut x = Tensor::cat(vec![star, hat], 1);
        let mask = plan.train_mask(&device);
        for (k, block) in p.model.blocks.iter().enumerate() {
            assert_close(
                fx,
                &format!("train.block{k}.in_star"),
                data(x.clone().narrow(1, 0, l)),
                TOL,
            );
            assert_close(
                fx,
                &format!("train.block{k}.in_hat"),
                data(x.clone().narrow(1, l, l)),
                TOL,
            );
            let cond = p.spec.layers[k]
                .cross
                .as_ref()
                .map(|c| ctx.token(c).unwrap());
            let (y, _) = block.forward(x, None, &mask, cond, false);
            assert_close(
                fx,
                &format!("train.block{k}.out_star"),
                data(y.clone().narrow(1, 0, l)),
                TOL,
            );
            assert_close(
                fx,
                &format!("train.block{k}.out_hat"),
                data(y.clone().narrow(1, l, l)),
                TOL,
            );
            x = match p.model.layer_norms.get(k) {
                Some(ln) => ln.forward(y),
                None => y,
            };
        }
    }
}

#[test]
fn reference_parity_eval_passes_and_heads() {
    let device = Device::flex();
    for fx in &Fixture::all() {
        let p = policy(fx, &device);
        let plan = p.plan(0).unwrap();
        let values = fx.values("input.tokens", &device);
        let ctx = fx.contexts("contexts_compute_loss", &device);
        let chunks = *plan.chunks.iter().max().unwrap();
        for c in 0..=chunks {
            eprintln!("{} chunk {c}", fx.name);
            let (out, _, cur) = p.chunk_pass(&plan, values.clone(), &ctx, c, false).unwrap();
            assert_close(fx, &format!("eval.chunk{c}.out"), data(out.clone()), TOL);
            // heads on the chunk's empty rows, in eval mode
            let t = plan.types[cur[0]];
            let ts = p.spec.token(t).unwrap();
            if ts.head.is_none() {
                continue;
            }
            let [_, s, _] = out.dims();
            let rows = out.narrow(1, s - cur.len(), cur.len());
            let raw = p.head_raw(t, rows, &ctx, false).unwrap();
            let b = values.dims()[0];
            match HeadKind::of(ts).unwrap() {
                HeadKind::Gmm { k, d, .. } => {
                    assert_close(fx, "heads.gmm_mlp_out", data_n(raw.clone()), TOL);
                    let (logits, mu, rv) = gmm_split(raw, k, d);
                    if k == 1 {
                        assert_close(fx, "heads.gmm_means", data_n(mu), TOL);
                        assert_close(fx, "heads.gmm_raw_logvar", data_n(rv), TOL);
                    } else {
                        assert_close(fx, "heads.gmm_logits", data_n(logits.unwrap()), TOL);
                        assert_close(fx, "heads.gmm_means", data_n(mu), TOL);
                        assert_close(fx, "heads.gmm_raw_logvar", data_n(rv), TOL);
                    }
                }
                HeadKind::Heatmap { .. } => {
                    let name = [
                        "heads.plan_logits".to_string(),
                        format!("heads.chunk{c}_heatmap_logits"),
                    ]
                    .into_iter()
                    .find(|n| fx.has(n))
                    .unwrap();
                    assert_close(fx, &name, data_n(raw), TOL);
                }
                HeadKind::Classes { .. } => {
                    let tn = fx.json["config"]["tokens"][t]["name"].as_str().unwrap();
                    let name = format!("heads.{tn}_logits");
                    assert_eq!(raw.dims()[0], b);
                    assert_close(fx, &name, data_n(raw), TOL);
                }
            }
        }
    }
}

#[test]
fn reference_parity_soft_labels_and_log_probs() {
    let device = Device::flex();
    for fx in &Fixture::all() {
        let p = policy(fx, &device);
        let plan = p.plan(0).unwrap();
        let values = fx.values("input.tokens", &device);
        let b = values.dims()[0];
        for t in &p.spec.tokens {
            let Ok(kind) = HeadKind::of(t) else { continue };
            let pos = plan.positions_of(t.id);
            let idx = int_tensor(&pos, &device);
            let tg = values
                .clone()
                .select(1, idx)
                .narrow(2, 0, t.dim)
                .reshape([b * pos.len(), t.dim]);
            if let HeadKind::Heatmap { h, w, sigma } = kind {
                let label = fx.json["config"]["tokens"][t.id]["predictor_kwargs"]["label_name"]
                    .as_str()
                    .unwrap();
                let got = soft_labels(&tg, h, w, sigma, &device).unwrap();
                assert_close(fx, &format!("ctx.{label}"), data_n(got), 1e-5);
            }
        }
        // +log p per dimension of the K = 1 GMM (the reference's per-dim values, summed)
        if fx.has("train.gmm_log_prob_per_dim") {
            let ctx = fx.contexts("contexts_compute_loss", &device);
            let ll = p.log_likelihood(&plan, values.clone(), &ctx).unwrap();
            let want = fx.t("train.gmm_log_prob_per_dim");
            let [_, n, d] = [want.shape[0], want.shape[1], want.shape[2]];
            let t = p
                .spec
                .tokens
                .iter()
                .find(|t| matches!(HeadKind::of(t), Ok(HeadKind::Gmm { .. })))
                .unwrap();
            let pos = plan.positions_of(t.id);
            assert_eq!(pos.len(), n);
            let llv = data_n(ll);
            for bi in 0..b {
                for (k, &pp) in pos.iter().enumerate() {
                    let sum: f32 = (0..d).map(|j| want.data[(bi * n + k) * d + j]).sum();
                    let got = llv[bi * plan.length + pp];
                    assert!(
                        (got - sum).abs() <= TOL * sum.abs().max(1.0),
                        "{}: log p {got} vs {sum}",
                        fx.name
                    );
                }
            }
        }
        // GMM K > 1 stores +log p itself in cond_log_probs
        if fx.has("train.cond_log_probs") {
            let ctx = fx.contexts("contexts_compute_loss", &device);
            let ll = data_n(p.log_likelihood(&plan, values.clone(), &ctx).unwrap());
            let want = fx.t("train.cond_log_probs");
            for t in &p.spec.tokens {
                if let Ok(HeadKind::Gmm { .. }) = HeadKind::of(t) {
                    for bi in 0..b {
                        for &pp in &plan.positions_of(t.id) {
                            let (g, w) =
                                (ll[bi * plan.length + pp], want.data[bi * plan.length + pp]);
                            assert!(
                                (g - w).abs() <= TOL * w.abs().max(1.0),
                                "{}: {g} vs {w}",
                                fx.name
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn reference_parity_greedy_generation() {
    let device = Device::flex();
    for fx in &Fixture::all() {
        let p = policy(fx, &device);
        let plan = p.plan(0).unwrap();
        let prompt_t = fx.t("gen.prompt");
        let out_t = fx.t("gen.output");
        let (b, pl, w) = (prompt_t.shape[0], prompt_t.shape[1], prompt_t.shape[2]);
        assert_eq!(out_t.shape[1], plan.length, "{}: generated length", fx.name);
        // the prompt's values in a [B, L, d] tensor of zeros
        let mut prompt = vec![0f32; b * plan.length * (w - 1)];
        for bi in 0..b {
            for i in 0..pl {
                for j in 0..w - 1 {
                    prompt[(bi * plan.length + i) * (w - 1) + j] =
                        prompt_t.data[(bi * pl + i) * w + j];
                }
            }
        }
        let prompt =
            Tensor::<3>::from_data(TensorData::new(prompt, [b, plan.length, w - 1]), &device);
        let ctx = fx.contexts(
            if fx.json.get("contexts_generate").is_some() {
                "contexts_generate"
            } else {
                "contexts_compute_loss"
            },
            &device,
        );
        // prompt tokens beyond the control ones are given (RLBench prompts only controls)
        let given: Vec<usize> = (0..pl).filter(|&i| !plan.control[i]).collect();
        for no_cache in [false, true] {
            let g = p
                .generate(
                    &plan,
                    prompt.clone(),
                    &ctx,
                    &GenerateOptions {
                        no_cache,
                        given: given.clone(),
                        ..GenerateOptions::default()
                    },
                )
                .unwrap();
            let got = data(g.values);
            let want: Vec<f32> = (0..b * plan.length)
                .flat_map(|r| out_t.data[r * w..r * w + w - 1].to_vec())
                .collect();
            let d = max_rel_diff(&got, &want);
            assert!(
                d <= TOL,
                "{}: generated sequence differs by {d:e} (cache: {})",
                fx.name,
                !no_cache
            );
        }
    }
}

#[test]
fn reference_parity_batchnorm_running_statistics() {
    // one loss computation updates the running statistics as PyTorch does
    // (momentum 0.1, the unbiased batch variance): burn's loss, and the
    // training step's gradients through burn's autodiff and through the
    // engine's backward, which computes the statistics itself
    for fx in &Fixture::all() {
        let mut names: Vec<String> = fx
            .tensors
            .tensors
            .keys()
            .filter_map(|k| {
                k.strip_prefix("bn_after_one_compute_loss.")
                    .map(str::to_string)
            })
            .collect();
        if names.is_empty() {
            continue;
        }
        names.sort();
        // `None`: burn's loss alone; else the gradients through that backprop
        for backprop in [None, Some(Backprop::Burn), Some(Backprop::Engine)] {
            let device = match backprop {
                None => Device::flex(),
                Some(_) => Device::flex().autodiff(),
            };
            let path = backprop.map_or("loss".to_string(), |bp| format!("{bp:?} backprop"));
            let p = policy(fx, &device);
            let plan = p.plan(0).unwrap();
            let ctx = fx.contexts("contexts_compute_loss", &device);
            let (values, w) = (fx.values("input.tokens", &device), weights(fx, &device));
            match backprop {
                None => {
                    p.loss(&plan, values, Some(targets(fx, &device)), &ctx, w, false)
                        .unwrap();
                }
                Some(bp) => {
                    p.loss_gradients(&plan, values, &ctx, w, bp)
                        .unwrap_or_else(|e| panic!("{} ({path}): {e}", fx.name));
                }
            }
            for n in &names {
                // token_predictors.<t>.corr_proj.<i>.running_<x>
                let parts: Vec<&str> = n.split('.').collect();
                let t: usize = parts[1].parse().unwrap();
                let cp = p.model.token_predictors[t].corr_proj.as_ref().unwrap();
                let bn = match parts[3] {
                    "1" => &cp.b1,
                    "4" => &cp.b4,
                    _ => &cp.b7,
                };
                let v = if parts[4] == "running_mean" {
                    bn.running_mean.value_sync()
                } else {
                    bn.running_var.value_sync()
                };
                let key = format!("bn_after_one_compute_loss.{n}");
                let d = max_rel_diff(&data_n(v), &fx.t(&key).data);
                assert!(d <= TOL, "{} ({path}): `{key}` differs by {d:e}", fx.name);
            }
        }
    }
}
