//! Training: every parameter gets a finite, non-zero gradient in every variant, and the tiny
//! model overfits one fixed batch.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarBuilder;
use gaussvla_model::flow;
use gaussvla_model::init::initial_weights;
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::{GaussVla, GaussVlaConfig, Switch, VisualTokens};
use gaussvla_train::{AdamWConfig, LrSchedule, TrainBatch, Trainer};

/// Gradient of the total loss (auxiliary weights at their targets) for every parameter.
fn check_gradients(cfg: &GaussVlaConfig) -> Result<()> {
    let dev = Device::Cpu;
    let weights = initial_weights(cfg, 3, &dev)?;
    let mut vars = Vec::new();
    let mut tensors = std::collections::HashMap::new();
    for (name, t) in &weights {
        let v = Var::from_tensor(t)?;
        tensors.insert(name.clone(), v.as_tensor().clone());
        vars.push((name.clone(), v));
    }
    let model = GaussVla::new(cfg, VarBuilder::from_tensors(tensors, DType::F32, &dev))?;
    let b = 2;
    let inputs = random_inputs(cfg, b, 4, &dev)?;
    let actions = random_normal(&[b, cfg.horizon, cfg.action_dim], 5, &dev)?;
    let noise = random_normal(&[b, cfg.horizon, cfg.action_dim], 6, &dev)?;
    let tau = Tensor::new(&[0.35f32, 0.8], &dev)?;
    let obs = model.observe(&inputs)?;
    let out = model.velocity(&obs, &flow::interpolate(&actions, &noise, &tau)?, &tau)?;
    let losses = model.losses(&obs, &out, &flow::target_velocity(&actions, &noise)?, None)?;
    let total = model.training_loss(&losses, flow::LAMBDA_GST, flow::LAMBDA_COT)?;
    let grads = total.backward()?;
    let mut bad = Vec::new();
    for (name, var) in &vars {
        // With cot_supervision off nothing trains the CoT head: it must receive no gradient.
        let expect_none = !cfg.cot_supervision.is_on() && name.starts_with("cot_head");
        // A key bias adds q·b_k to all of one query's logits, which the softmax cancels: its
        // true gradient is 0 in every attention block (float noise in a standard
        // implementation, absent in the decoder's query-side form).
        let key_bias = name.ends_with("k_proj.bias");
        match grads.get(var.as_tensor()) {
            None if expect_none || key_bias => {}
            Some(g) if key_bias => {
                let max = g.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                if max > 1e-4 {
                    bad.push(format!("{name}: key-bias gradient {max} should vanish"));
                }
            }
            None => bad.push(format!("{name}: no gradient")),
            Some(_) if expect_none => bad.push(format!("{name}: unexpected gradient")),
            Some(g) => {
                let v = g.flatten_all()?.to_vec1::<f32>()?;
                if v.iter().any(|x| !x.is_finite()) {
                    bad.push(format!("{name}: non-finite gradient"));
                } else if v.iter().all(|x| *x == 0.0) {
                    bad.push(format!("{name}: zero gradient"));
                }
            }
        }
    }
    assert!(bad.is_empty(), "{:?} {:?}: {bad:#?}", cfg.visual_tokens, cfg.dacot);
    Ok(())
}

#[test]
fn every_parameter_gets_a_finite_nonzero_gradient_in_every_variant() -> Result<()> {
    let tiny = GaussVlaConfig::tiny();
    for visual in [VisualTokens::Gst, VisualTokens::Flat2d, VisualTokens::Flat2dDepth] {
        for dacot in [Switch::ON, Switch::OFF] {
            check_gradients(&GaussVlaConfig { visual_tokens: visual, dacot, ..tiny.clone() })?;
        }
    }
    check_gradients(&GaussVlaConfig { cot_supervision: Switch::OFF, ..tiny.clone() })?;
    check_gradients(&GaussVlaConfig { confidence_bias: Switch::OFF, ..tiny.clone() })?;
    check_gradients(&GaussVlaConfig { proprio_dim: 4, ..tiny.clone() })?;
    check_gradients(&GaussVlaConfig { gst_frame: gaussvla_model::GstFrame::World, ..tiny.clone() })?;
    check_gradients(&GaussVlaConfig { proprio_dim: 2, visual_tokens: VisualTokens::Flat2d, ..tiny.clone() })?;
    check_gradients(&GaussVlaConfig { t_obs: 2, num_cameras: 1, ..tiny })
}

#[test]
fn tiny_model_overfits_one_batch() -> Result<()> {
    let cfg = GaussVlaConfig::tiny();
    let dev = Device::Cpu;
    let weights = initial_weights(&cfg, 11, &dev)?;
    let steps = 300;
    let schedule = LrSchedule { peak: 3e-3, warmup_steps: 20, total_steps: steps, floor_fraction: 0.1 };
    let opt = AdamWConfig { weight_decay: 0.0, ..Default::default() };
    // steps_per_epoch = 1: the auxiliary weights reach their targets after 5 steps.
    let mut trainer = Trainer::new(&cfg, &weights, opt, schedule, 1, 12, &dev)?;
    let batch = TrainBatch::from_inputs(
        random_inputs(&cfg, 4, 13, &dev)?,
        (random_normal(&[4, cfg.horizon, cfg.action_dim], 14, &dev)? * 0.5)?,
        None,
    );
    // Loss with a fixed set of τ, ε: the average over several draws, before and after.
    let eval = |t: &mut Trainer| -> Result<f64> {
        let mut sum = 0.0;
        for i in 0..16 {
            sum += t.loss(&batch, &mut gaussvla_train::step_rng(1000, i))?.0.to_scalar::<f32>()? as f64;
        }
        Ok(sum / 16.0)
    };
    let before = eval(&mut trainer)?;
    for _ in 0..steps {
        let s = trainer.step(&batch)?;
        assert!(s.loss.is_finite() && s.grad_norm.is_finite());
    }
    let after = eval(&mut trainer)?;
    eprintln!("overfit: total loss {before:.4} → {after:.4} in {steps} steps");
    assert!(after * 10.0 < before, "total loss {before:.4} → {after:.4}: less than a 10× fall");
    Ok(())
}

/// A run saved after 3 steps and resumed gives, step for step, the losses of the run that was
/// never interrupted (weights, AdamW moments, step count, EMA and per-step randomness).
#[test]
fn a_resumed_run_repeats_the_uninterrupted_one_exactly() -> Result<()> {
    let cfg = GaussVlaConfig::tiny();
    let dev = Device::Cpu;
    let weights = initial_weights(&cfg, 21, &dev)?;
    let schedule = LrSchedule { peak: 1e-3, warmup_steps: 2, total_steps: 6, floor_fraction: 0.1 };
    let opt = AdamWConfig::default();
    let batch = TrainBatch::from_inputs(
        random_inputs(&cfg, 2, 22, &dev)?,
        random_normal(&[2, cfg.horizon, cfg.action_dim], 23, &dev)?,
        Some(Tensor::new(&[[1f32, 1., 1., 0.], [1., 1., 1., 1.]], &dev)?),
    );
    let new = || Trainer::new(&cfg, &weights, opt, schedule, 2, 24, &dev)?.with_ema(0.9);
    let mut straight = new()?;
    let full: Vec<f64> = (0..6).map(|_| straight.step(&batch).map(|s| s.loss)).collect::<Result<_>>()?;

    let dir = std::env::temp_dir().join(format!("gaussvla-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut first = new()?;
    let mut resumed_losses: Vec<f64> =
        (0..3).map(|_| first.step(&batch).map(|s| s.loss)).collect::<Result<_>>()?;
    first.save(&dir)?;
    drop(first);
    let mut second = Trainer::resume(&dir, opt, schedule, 2, 24, &dev)?;
    assert_eq!(second.optimizer().step_count(), 3);
    for _ in 0..3 {
        resumed_losses.push(second.step(&batch)?.loss);
    }
    assert_eq!(resumed_losses, full);
    let (a, b) = (straight.ema().unwrap().weights(&dev)?, second.ema().unwrap().weights(&dev)?);
    for (name, t) in &a {
        let diff = (t - &b[name])?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert_eq!(diff, 0.0, "EMA of {name}");
    }
    // The checkpoint is also a plain model checkpoint.
    gaussvla_model::checkpoint::Checkpoint::load(&dir, &dev).expect("loadable model checkpoint");
    // A damaged training state is an error naming the file and tensor.
    let state = dir.join(gaussvla_train::TRAINING_STATE_FILE);
    let good = candle_core::safetensors::load(&state, &dev)?;
    let mut tensors = good.clone();
    tensors.remove("m.velocity_head.weight");
    candle_core::safetensors::save(&tensors, &state)?;
    let err = Trainer::resume(&dir, opt, schedule, 2, 24, &dev).err().expect("should fail").to_string();
    assert!(err.contains("training_state.safetensors") && err.contains("m.velocity_head.weight"), "{err}");
    // So is an EMA decay that is not one number in [0, 1).
    for decay in [
        Tensor::zeros(0, candle_core::DType::F64, &dev)?,
        Tensor::new(&[0.9f64, 0.9], &dev)?,
        Tensor::new(&[1.5f64], &dev)?,
    ] {
        let mut tensors = good.clone();
        tensors.insert("ema_decay".into(), decay);
        candle_core::safetensors::save(&tensors, &state)?;
        let err = Trainer::resume(&dir, opt, schedule, 2, 24, &dev).err().expect("should fail").to_string();
        assert!(
            err.contains("training_state.safetensors: `ema_decay` should be one number in [0, 1)"),
            "{err}"
        );
    }
    Ok(())
}

/// Gradients of the total loss on one batch: (weight name, gradient as f32 values).
fn gradients(trainer: &Trainer, batch: &TrainBatch) -> Result<Vec<(String, Vec<f32>)>> {
    let (total, _) = trainer.loss(batch, &mut gaussvla_train::step_rng(7, 0))?;
    let grads = total.backward()?;
    trainer
        .optimizer()
        .params()
        .iter()
        .filter_map(|(name, var)| grads.get(var.as_tensor()).map(|g| (name, g)))
        .map(|(name, g)| {
            assert_eq!(g.dtype(), DType::F32, "{name}: the master weight's gradient must be f32");
            Ok((name.clone(), g.flatten_all()?.to_vec1::<f32>()?))
        })
        .collect()
}

/// A tiny batch of pixels for the trainable patch encoder (B = 4).
fn pixel_batch(cfg: &GaussVlaConfig, dev: &Device) -> Result<TrainBatch> {
    let b = 4;
    let inputs = random_inputs(cfg, b, 31, dev)?;
    let s = cfg.image_size;
    let pixels = Tensor::rand(0f32, 1f32, (b, cfg.t_obs, cfg.num_cameras, 3, s, s), dev)?;
    let mut batch = TrainBatch::from_inputs(
        inputs,
        (random_normal(&[b, cfg.horizon, cfg.action_dim], 32, dev)? * 0.5)?,
        None,
    );
    batch.semantic = gaussvla_train::Semantic::Pixels(pixels);
    Ok(batch)
}

/// Mixed precision (bf16 forward and backward on casts of f32 master weights) gives every
/// weight an f32 gradient close to the f32 run's, and trains: the loss falls and the weights
/// stay f32.
#[test]
fn bf16_mixed_precision_matches_f32_gradients_and_trains() -> Result<()> {
    use gaussvla_train::config::Precision;
    let cfg = GaussVlaConfig::tiny();
    let dev = Device::Cpu;
    let mut weights = initial_weights(&cfg, 41, &dev)?;
    weights.extend(gaussvla_train::initial_encoder_weights(&cfg, 42, &dev)?);
    let steps = 150;
    let schedule = LrSchedule { peak: 3e-3, warmup_steps: 20, total_steps: steps, floor_fraction: 0.1 };
    let opt = AdamWConfig { weight_decay: 0.0, ..Default::default() };
    let new = |p: Precision| {
        Ok::<_, candle_core::Error>(
            Trainer::new(&cfg, &weights, opt, schedule, 1, 43, &dev)?.with_precision(p),
        )
    };
    let batch = pixel_batch(&cfg, &dev)?;

    let (full, mixed) =
        (gradients(&new(Precision::F32)?, &batch)?, gradients(&new(Precision::Bf16)?, &batch)?);
    let names = |g: &[(String, Vec<f32>)]| g.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&full), names(&mixed), "the same weights get gradients");
    let encoder_prefix = format!("{}.", gaussvla_model::patch_encoder::PREFIX);
    assert!(full.iter().any(|(n, _)| n.starts_with(&encoder_prefix)), "the patch encoder trains");
    let (mut dot, mut nf, mut nm, mut diff) = (0f64, 0f64, 0f64, 0f64);
    for ((_, f), (_, m)) in full.iter().zip(&mixed) {
        for (a, b) in f.iter().zip(m) {
            let (a, b) = (*a as f64, *b as f64);
            assert!(b.is_finite());
            dot += a * b;
            nf += a * a;
            nm += b * b;
            diff += (a - b) * (a - b);
        }
    }
    let cosine = dot / (nf.sqrt() * nm.sqrt());
    let relative = diff.sqrt() / nf.sqrt();
    eprintln!("bf16 mixed precision against f32: gradient cosine {cosine:.5}, relative error {relative:.4}");
    // Close to f32, and not f32 itself: bf16's rounding shows in the gradients.
    assert!(
        cosine > 0.99 && relative < 0.15 && relative > 1e-4,
        "cosine {cosine}, relative error {relative}"
    );

    let mut trainer = new(Precision::Bf16)?;
    let eval = |t: &Trainer| -> Result<f64> {
        let mut sum = 0.0;
        for i in 0..8 {
            sum += t.loss(&batch, &mut gaussvla_train::step_rng(1000, i))?.0.to_scalar::<f32>()? as f64;
        }
        Ok(sum / 8.0)
    };
    let before = eval(&trainer)?;
    for _ in 0..steps {
        let s = trainer.step(&batch)?;
        assert!(s.loss.is_finite() && s.grad_norm.is_finite());
    }
    let after = eval(&trainer)?;
    eprintln!("bf16 overfit: total loss {before:.4} → {after:.4} in {steps} steps");
    assert!(after * 5.0 < before, "total loss {before:.4} → {after:.4}: less than a 5× fall");
    for (name, w) in trainer.weights()? {
        assert_eq!(w.dtype(), DType::F32, "{name}: master weights stay f32");
    }
    Ok(())
}

/// Replaces tensor `name` of the safetensors file `path` by `f(tensor)`.
fn poison(path: &std::path::Path, name: &str, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<()> {
    let mut tensors = candle_core::safetensors::load(path, &Device::Cpu)?;
    let t = tensors.get_mut(name).unwrap_or_else(|| panic!("{}: no tensor `{name}`", path.display()));
    *t = f(t)?;
    candle_core::safetensors::save(&tensors, path)
}

/// One value of a tensor set to `v` (the others kept).
fn with_value(t: &Tensor, v: f32) -> Result<Tensor> {
    let mut values = t.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?;
    let last = values.len() - 1;
    values[last] = v;
    Tensor::from_vec(values, t.shape(), t.device())?.to_dtype(t.dtype())
}

/// Non-finite values that would surface only as a NaN loss are refused where they are read,
/// naming the file and tensor: AdamW moments (and negative second moments) and EMA weights of
/// training_state.safetensors, and the weights of semantic_encoder.safetensors (as those of
/// model.safetensors are); and a trainer whose weights are not finite saves nothing.
#[test]
fn non_finite_training_state_and_encoder_weights_are_refused_by_name() -> Result<()> {
    use gaussvla_train::{load_encoder, SEMANTIC_ENCODER_FILE, TRAINING_STATE_FILE};
    let cfg = GaussVlaConfig::tiny();
    let dev = Device::Cpu;
    let mut weights = initial_weights(&cfg, 51, &dev)?;
    weights.extend(gaussvla_train::initial_encoder_weights(&cfg, 52, &dev)?);
    let schedule = LrSchedule { peak: 1e-3, warmup_steps: 1, total_steps: 4, floor_fraction: 0.1 };
    let opt = AdamWConfig::default();
    let mut trainer = Trainer::new(&cfg, &weights, opt, schedule, 1, 53, &dev)?.with_ema(0.9)?;
    let batch = pixel_batch(&cfg, &dev)?;
    trainer.step(&batch)?;
    assert_eq!(trainer.non_finite_tensor()?, None);

    let dir = std::env::temp_dir().join(format!("gaussvla-nonfinite-state-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    trainer.save(&dir)?;
    let state = dir.join(TRAINING_STATE_FILE);
    let encoder = dir.join(SEMANTIC_ENCODER_FILE);
    let (state_bytes, encoder_bytes) = (std::fs::read(&state)?, std::fs::read(&encoder)?);
    let resume = || Trainer::resume(&dir, opt, schedule, 1, 53, &dev).err().expect("should fail").to_string();
    Trainer::resume(&dir, opt, schedule, 1, 53, &dev).expect("the saved checkpoint resumes");

    let cases: [(&str, f32, &str); 5] = [
        ("m.velocity_head.weight", f32::NAN, "non-finite value (NaN)"),
        ("m.velocity_head.weight", f32::INFINITY, "non-finite value (inf)"),
        ("v.velocity_head.weight", f32::NEG_INFINITY, "non-finite value (-inf)"),
        ("v.velocity_head.weight", -1e-3, "negative second moment"),
        ("ema.velocity_head.weight", f32::NAN, "non-finite value (NaN)"),
    ];
    for (name, value, what) in cases {
        std::fs::write(&state, &state_bytes)?;
        poison(&state, name, |t| with_value(t, value))?;
        let err = resume();
        assert!(
            err.contains(TRAINING_STATE_FILE) && err.contains(&format!("`{name}`")) && err.contains(what),
            "{name} = {value}: {err}"
        );
    }
    std::fs::write(&state, &state_bytes)?;

    // The patch encoder's weights are checked as the model's are, by resume and by serving's
    // load_encoder.
    let encoder_weight = {
        let tensors = candle_core::safetensors::load(&encoder, &dev)?;
        let mut names: Vec<String> = tensors.into_keys().collect();
        names.sort();
        names.remove(0)
    };
    for value in [f32::NAN, f32::INFINITY] {
        std::fs::write(&encoder, &encoder_bytes)?;
        poison(&encoder, &encoder_weight, |t| with_value(t, value))?;
        let err = resume();
        assert!(err.contains(SEMANTIC_ENCODER_FILE) && err.contains(&format!("`{encoder_weight}`")), "{err}");
        assert!(err.contains("non-finite"), "{err}");
        let err = load_encoder(&dir, &cfg, &dev).expect_err("should fail").to_string();
        assert!(err.contains(SEMANTIC_ENCODER_FILE) && err.contains(&format!("`{encoder_weight}`")), "{err}");
    }
    std::fs::write(&encoder, &encoder_bytes)?;
    assert!(load_encoder(&dir, &cfg, &dev)?.is_some());

    // A huge learning rate makes the weights infinite: the trainer names one and saves nothing.
    let huge = LrSchedule { peak: 1e300, ..schedule };
    let mut diverged = Trainer::new(&cfg, &weights, opt, huge, 1, 53, &dev)?;
    diverged.step(&batch)?;
    let bad = diverged.non_finite_tensor()?.expect("a non-finite weight");
    assert!(weights.contains_key(&bad), "{bad}");
    let target = dir.join("diverged");
    let err = diverged.save(&target).expect_err("should refuse").to_string();
    assert!(err.contains(&format!("`{bad}`")) && err.contains("NaN or infinite"), "{err}");
    assert!(!target.exists(), "nothing of the refused checkpoint is written");
    std::fs::remove_dir_all(&dir).unwrap();
    Ok(())
}

/// The finiteness check of checkpoint time: one reduction per tensor, any float dtype; huge
/// finite values pass.
#[test]
fn first_non_finite_names_the_first_bad_tensor() -> Result<()> {
    use gaussvla_train::trainer::first_non_finite;
    let dev = Device::Cpu;
    let fine = Tensor::new(&[1e38f32, -3e38, 0.0], &dev)?;
    let nan = Tensor::new(&[1f32, f32::NAN], &dev)?;
    let inf = Tensor::new(&[f32::NEG_INFINITY, 1.0], &dev)?.to_dtype(DType::BF16)?;
    let empty = Tensor::zeros(0, DType::F32, &dev)?;
    assert_eq!(first_non_finite([("a", &fine), ("e", &empty)])?, None);
    assert_eq!(first_non_finite(std::iter::empty())?, None);
    assert_eq!(first_non_finite([("a", &fine), ("b", &inf), ("c", &nan)])?.as_deref(), Some("b"));
    assert_eq!(first_non_finite([("c", &nan), ("b", &inf)])?.as_deref(), Some("c"));
    Ok(())
}
