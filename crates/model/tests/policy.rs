//! The policy end to end at the tiny configuration: output names and shapes for every variant,
//! the observation cache, the sampler, and the variant switches.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Result, Tensor};
use gaussvla_model::init::initial_weights;
use gaussvla_model::interface::{run_forward, run_sample, InputReader};
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::{
    checkpoint, flow, GaussVla, GaussVlaConfig, GstFrame, PolicyInputs, Switch, VisualTokens,
};

fn model(cfg: &GaussVlaConfig, seed: u64) -> Result<GaussVla> {
    let w = initial_weights(cfg, seed, &Device::Cpu)?;
    Ok(checkpoint::policy_from_weights(cfg, &w, &Device::Cpu).expect("policy"))
}

fn forward_inputs(cfg: &GaussVlaConfig, b: usize) -> Result<HashMap<String, Tensor>> {
    let dev = Device::Cpu;
    let inp = random_inputs(cfg, b, 1, &dev)?;
    let actions = random_normal(&[b, cfg.horizon, cfg.action_dim], 2, &dev)?;
    let noise = random_normal(&[b, cfg.horizon, cfg.action_dim], 3, &dev)?;
    let tau = Tensor::from_vec((0..b).map(|i| 0.2 + 0.6 * i as f32 / b as f32).collect(), b, &dev)?;
    let z_tau = flow::interpolate(&actions, &noise, &tau)?;
    let mut named = HashMap::from([
        ("semantic".to_string(), inp.semantic),
        ("depth".to_string(), inp.depth),
        ("intrinsics".to_string(), inp.intrinsics),
        ("language".to_string(), inp.language),
        ("tau".to_string(), tau),
        ("z_tau".to_string(), z_tau),
        ("actions".to_string(), actions),
        ("noise".to_string(), noise),
    ]);
    if let Some(state) = inp.proprio {
        named.insert("proprio".to_string(), state);
    }
    if let Some(poses) = inp.extrinsics {
        named.insert("extrinsics".to_string(), poses);
    }
    Ok(named)
}

/// max |a − b| over every element.
fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
    (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
}

/// The error `forward` gives on these input tensors.
fn forward_error(tensors: &HashMap<String, Tensor>, model: &GaussVla) -> String {
    run_forward(model, &InputReader::new(Path::new("in.safetensors"), tensors)).unwrap_err().to_string()
}

fn variants() -> Vec<GaussVlaConfig> {
    let mut out = Vec::new();
    for visual in [VisualTokens::Gst, VisualTokens::Flat2d, VisualTokens::Flat2dDepth] {
        for dacot in [Switch::ON, Switch::OFF] {
            out.push(GaussVlaConfig { visual_tokens: visual, dacot, ..GaussVlaConfig::tiny() });
        }
    }
    out.push(GaussVlaConfig { proprio_dim: 4, ..GaussVlaConfig::tiny() });
    out.push(GaussVlaConfig { gst_frame: GstFrame::World, ..GaussVlaConfig::tiny() });
    out.push(GaussVlaConfig {
        proprio_dim: 3,
        visual_tokens: VisualTokens::Flat2d,
        ..GaussVlaConfig::tiny()
    });
    out
}

#[test]
fn forward_outputs_have_the_names_and_shapes_of_the_spec() -> Result<()> {
    let b = 3;
    for cfg in variants() {
        let m = model(&cfg, 0)?;
        let tensors = forward_inputs(&cfg, b)?;
        let out = run_forward(&m, &InputReader::new(Path::new("in"), &tensors)).expect("forward");
        let (h, a) = (cfg.horizon, cfg.action_dim);
        let p = cfg.num_patches();
        let mut expected: Vec<(&str, Vec<usize>)> = vec![
            ("velocity", vec![b, h, a]),
            ("gst.tokens", vec![b, cfg.num_visual_tokens(), cfg.d_gst]),
            ("loss.fm", vec![]),
        ];
        if cfg.has_gst() {
            expected.push(("gst.mu", vec![b, cfg.t_obs, cfg.num_cameras, p, 3]));
            expected.push(("gst.alpha", vec![b, cfg.t_obs, cfg.num_cameras, p]));
            expected.push(("loss.gst", vec![]));
        }
        if cfg.dacot.is_on() {
            expected.push(("cot_velocity", vec![b, h, a]));
            expected.push(("dacot.tokens", vec![b, cfg.cot_queries, cfg.d_cot]));
            expected.push(("loss.cot", vec![]));
        }
        let mut names: Vec<&str> = out.keys().map(|k| k.as_str()).collect();
        names.sort();
        let mut want: Vec<&str> = expected.iter().map(|(n, _)| *n).collect();
        want.sort();
        assert_eq!(names, want, "{:?} dacot {:?}", cfg.visual_tokens, cfg.dacot);
        for (name, shape) in expected {
            assert_eq!(out[name].dims(), shape.as_slice(), "{name}");
            let finite = out[name].flatten_all()?.to_vec1::<f32>()?.iter().all(|v| v.is_finite());
            assert!(finite, "{name} is not finite");
        }
        let sampled = run_sample(&m, &InputReader::new(Path::new("in"), &tensors)).expect("sample");
        assert_eq!(sampled["actions"].dims(), &[b, h, a]);
    }
    Ok(())
}

#[test]
fn batch_elements_are_independent() -> Result<()> {
    // Running a batch gives, row by row, what running each sample alone gives.
    let cfg = GaussVlaConfig::tiny();
    let m = model(&cfg, 4)?;
    let all = forward_inputs(&cfg, 2)?;
    let out = run_forward(&m, &InputReader::new(Path::new("in"), &all)).expect("forward");
    for i in 0..2 {
        let one: HashMap<String, Tensor> =
            all.iter().map(|(k, v)| (k.clone(), v.narrow(0, i, 1).unwrap())).collect();
        let single = run_forward(&m, &InputReader::new(Path::new("in"), &one)).expect("forward");
        for name in ["velocity", "cot_velocity", "gst.tokens", "dacot.tokens", "gst.mu"] {
            let diff = (out[name].narrow(0, i, 1)? - &single[name])?.abs()?.flatten_all()?.max(0)?;
            assert!(diff.to_scalar::<f32>()? < 1e-5, "{name} row {i}");
        }
    }
    Ok(())
}

#[test]
fn sampling_reuses_the_observation_and_equals_recomputing_it_each_step() -> Result<()> {
    let cfg = GaussVlaConfig::tiny();
    let m = model(&cfg, 5)?;
    let dev = Device::Cpu;
    let inputs = random_inputs(&cfg, 2, 9, &dev)?;
    let noise = random_normal(&[2, cfg.horizon, cfg.action_dim], 10, &dev)?;
    let cached = m.sample(&inputs, &noise)?;
    // Reference: the observation recomputed at every Euler step.
    let mut z = noise.clone();
    for tau in flow::euler_times(cfg.euler_steps) {
        let obs = m.observe(&inputs)?;
        let v = m.velocity(&obs, &z, &Tensor::full(tau as f32, 2, &dev)?)?.velocity;
        z = (&z - (v * (1.0 / cfg.euler_steps as f64))?)?;
    }
    let diff = (cached - z)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert_eq!(diff, 0.0);
    Ok(())
}

#[test]
fn the_sequence_length_follows_the_variant() {
    let tiny = GaussVlaConfig::tiny();
    assert_eq!(tiny.seq_len(), 2 + 2 * 8 + 2 + 4);
    let flat = GaussVlaConfig { visual_tokens: VisualTokens::Flat2d, dacot: Switch::OFF, ..tiny };
    assert_eq!(flat.seq_len(), 2 + 2 * 16 + 4);
    assert_eq!(GaussVlaConfig::paper().seq_len(), 272);
    let proprio = GaussVlaConfig { proprio_dim: 4, ..GaussVlaConfig::paper() };
    assert_eq!(proprio.seq_len(), 273);
}

#[test]
fn the_robot_state_token_is_read_and_changes_only_the_backbone() -> Result<()> {
    let cfg = GaussVlaConfig { proprio_dim: 4, ..GaussVlaConfig::tiny() };
    let weights = initial_weights(&cfg, 11, &Device::Cpu)?;
    assert_eq!(weights["embed.proprio_proj.weight"].dims(), &[cfg.d_model, 4]);
    assert_eq!(weights["embed.proprio_proj.bias"].dims(), &[cfg.d_model]);
    assert_eq!(weights["embed.pos"].dims(), &[cfg.seq_len(), cfg.d_model]);
    let without = initial_weights(&GaussVlaConfig::tiny(), 11, &Device::Cpu)?;
    assert!(!without.keys().any(|k| k.contains("proprio")));
    assert_eq!(weights.len(), without.len() + 2);

    let m = model(&cfg, 11)?;
    let dev = Device::Cpu;
    let mut inputs = random_inputs(&cfg, 2, 3, &dev)?;
    let z = random_normal(&[2, cfg.horizon, cfg.action_dim], 4, &dev)?;
    let tau = Tensor::new(&[0.4f32, 0.8], &dev)?;
    let first_obs = m.observe(&inputs)?;
    let first = m.velocity(&first_obs, &z, &tau)?;
    // Another state of the second sample only.
    let state = inputs.proprio.clone().unwrap();
    let moved = Tensor::cat(&[state.narrow(0, 0, 1)?, (state.narrow(0, 1, 1)? + 1.0)?], 0)?;
    inputs.proprio = Some(moved);
    let second_obs = m.observe(&inputs)?;
    let second = m.velocity(&second_obs, &z, &tau)?;
    // The visual tokens and DA-CoT do not read the state; the velocity does, per sample.
    assert_eq!(max_diff(&first_obs.visual_tokens, &second_obs.visual_tokens)?, 0.0);
    let dacot = |o: &gaussvla_model::policy::VelocityOutput| o.dacot_tokens.clone().unwrap();
    assert_eq!(max_diff(&dacot(&first), &dacot(&second))?, 0.0);
    let v = |o: &gaussvla_model::policy::VelocityOutput, i| o.velocity.narrow(0, i, 1);
    assert_eq!(max_diff(&v(&first, 0)?, &v(&second, 0)?)?, 0.0);
    assert!(max_diff(&v(&first, 1)?, &v(&second, 1)?)? > 1e-4, "the state had no effect");
    Ok(())
}

#[test]
fn world_frame_gaussians_read_the_poses_in_their_fourier_features_only() -> Result<()> {
    let camera = GaussVlaConfig::tiny();
    let world = GaussVlaConfig { gst_frame: GstFrame::World, ..camera.clone() };
    let weights = initial_weights(&camera, 13, &Device::Cpu)?;
    let m_cam = checkpoint::policy_from_weights(&camera, &weights, &Device::Cpu).unwrap();
    let m_world = checkpoint::policy_from_weights(&world, &weights, &Device::Cpu).unwrap();
    let dev = Device::Cpu;
    let mut inputs = random_inputs(&world, 2, 5, &dev)?;
    // Identity poses: the world frame is every camera's frame, so the tokens are the paper's.
    let posed = m_world.observe(&inputs)?;
    let identity = Tensor::eye(4, candle_core::DType::F32, &dev)?.broadcast_as((2, 2, 4, 4))?.contiguous()?;
    let plain = m_cam.observe(&PolicyInputs { extrinsics: None, ..inputs.clone() })?;
    inputs.extrinsics = Some(identity);
    let same = m_world.observe(&inputs)?;
    assert!(max_diff(&same.visual_tokens, &plain.visual_tokens)? < 1e-6);
    // Real poses change the tokens but not μ, α or L_GST (which stay in the camera frame).
    assert!(max_diff(&posed.visual_tokens, &plain.visual_tokens)? > 1e-3);
    let (g_posed, g_plain) = (posed.gst.unwrap(), plain.gst.unwrap());
    assert_eq!(max_diff(&g_posed.mu, &g_plain.mu)?, 0.0);
    assert_eq!(max_diff(&g_posed.loss, &g_plain.loss)?, 0.0);
    // Poses are required exactly for world-frame GST models, and checked.
    let mut tensors = forward_inputs(&world, 2)?;
    let scaled = (tensors["extrinsics"].clone() * 2.0)?;
    tensors.insert("extrinsics".into(), scaled);
    let e = forward_error(&tensors, &m_world);
    assert!(e.contains("tensor `extrinsics`") && e.contains("batch 0 camera 0"), "{e}");
    tensors.remove("extrinsics");
    assert!(forward_error(&tensors, &m_world).contains("missing tensor `extrinsics`"));
    let mut plain_inputs = forward_inputs(&camera, 2)?;
    plain_inputs.insert(
        "extrinsics".into(),
        Tensor::eye(4, candle_core::DType::F32, &dev)?.broadcast_as((2, 2, 4, 4))?.contiguous()?,
    );
    assert!(forward_error(&plain_inputs, &m_cam).contains("does not read camera poses"));
    Ok(())
}

#[test]
fn the_robot_state_input_is_checked_by_name_and_shape() -> Result<()> {
    let cfg = GaussVlaConfig { proprio_dim: 4, ..GaussVlaConfig::tiny() };
    let m = model(&cfg, 12)?;
    let mut tensors = forward_inputs(&cfg, 2)?;
    tensors.insert("proprio".into(), random_normal(&[2, 3], 1, &Device::Cpu)?);
    let e = forward_error(&tensors, &m);
    assert!(e.contains("in.safetensors") && e.contains("`proprio`") && e.contains("[2, 4]"), "{e}");
    tensors.remove("proprio");
    let e = forward_error(&tensors, &m);
    assert!(e.contains("missing tensor `proprio`"), "{e}");
    tensors
        .insert("proprio".into(), Tensor::new(&[[0f32, 1., f32::NAN, 2.], [0., 0., 0., 0.]], &Device::Cpu)?);
    assert!(forward_error(&tensors, &m).contains("non-finite"));
    // A state sent to a model without the token is refused, not silently ignored.
    let plain = model(&GaussVlaConfig::tiny(), 12)?;
    let mut tensors = forward_inputs(&GaussVlaConfig::tiny(), 2)?;
    tensors.insert("proprio".into(), random_normal(&[2, 4], 1, &Device::Cpu)?);
    assert!(forward_error(&tensors, &plain).contains("proprio_dim = 0"));
    // And the policy itself refuses a missing state.
    let mut inputs = random_inputs(&cfg, 1, 1, &Device::Cpu)?;
    inputs.proprio = None;
    assert!(m.observe(&inputs).unwrap_err().to_string().contains("`proprio` is missing"));
    Ok(())
}

#[test]
fn confidence_bias_switch_changes_the_pooling_only() -> Result<()> {
    let on = GaussVlaConfig::tiny();
    let off = GaussVlaConfig { confidence_bias: Switch::OFF, ..on.clone() };
    let weights = initial_weights(&on, 6, &Device::Cpu)?;
    let m_on = checkpoint::policy_from_weights(&on, &weights, &Device::Cpu).unwrap();
    let m_off = checkpoint::policy_from_weights(&off, &weights, &Device::Cpu).unwrap();
    let inputs = random_inputs(&on, 1, 7, &Device::Cpu)?;
    let (a, b) = (m_on.observe(&inputs)?, m_off.observe(&inputs)?);
    let (ga, gb) = (a.gst.unwrap(), b.gst.unwrap());
    let same_mu = (ga.mu - gb.mu)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert_eq!(same_mu, 0.0);
    let token_diff = (a.visual_tokens - b.visual_tokens)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert!(token_diff > 1e-4, "log α bias had no effect");
    Ok(())
}

#[test]
fn cot_supervision_off_drops_the_cot_term_from_training_loss() -> Result<()> {
    let on = GaussVlaConfig::tiny();
    let off = GaussVlaConfig { cot_supervision: Switch::OFF, ..on.clone() };
    let weights = initial_weights(&on, 8, &Device::Cpu)?;
    let dev = Device::Cpu;
    let inputs = random_inputs(&on, 2, 1, &dev)?;
    let z = random_normal(&[2, on.horizon, on.action_dim], 2, &dev)?;
    let tau = Tensor::new(&[0.3f32, 0.7], &dev)?;
    let mut totals = Vec::new();
    for cfg in [&on, &off] {
        let m = checkpoint::policy_from_weights(cfg, &weights, &dev).unwrap();
        let obs = m.observe(&inputs)?;
        let out = m.velocity(&obs, &z, &tau)?;
        let losses = m.losses(&obs, &out, &z, None)?;
        let total = m.training_loss(&losses, 0.05, 0.1)?.to_scalar::<f32>()?;
        let fm = losses.fm.to_scalar::<f32>()?;
        let gst = losses.gst.unwrap().to_scalar::<f32>()?;
        let cot = losses.cot.unwrap().to_scalar::<f32>()?;
        totals.push((total, fm + 0.05 * gst, fm + 0.05 * gst + 0.1 * cot));
    }
    assert!((totals[0].0 - totals[0].2).abs() < 1e-5);
    assert!((totals[1].0 - totals[1].1).abs() < 1e-5);
    Ok(())
}

#[test]
fn the_paper_configuration_runs_at_full_size() -> Result<()> {
    let cfg = GaussVlaConfig::paper();
    let specs = gaussvla_model::init::parameter_specs(&cfg)?;
    let params: usize = specs.iter().map(|s| s.shape.elem_count()).sum();
    assert_eq!(params, 25_937_431);
    let m = model(&cfg, 0)?;
    let tensors = forward_inputs(&cfg, 1)?;
    let out = run_forward(&m, &InputReader::new(Path::new("in"), &tensors)).expect("forward");
    assert_eq!(out["gst.tokens"].dims(), &[1, 256, 512]);
    assert_eq!(out["gst.mu"].dims(), &[1, 1, 2, 256, 3]);
    assert_eq!(out["dacot.tokens"].dims(), &[1, 4, 512]);
    assert_eq!(out["velocity"].dims(), &[1, 10, 7]);
    for v in out.values() {
        assert!(v.flatten_all()?.to_vec1::<f32>()?.iter().all(|x| x.is_finite()));
    }
    Ok(())
}

/// bf16 inference (weights and activations in bf16, the fused ops and the Euler state in f32)
/// samples what f32 samples, within bf16's precision, for every variant's token path.
#[test]
fn bf16_sampling_is_close_to_f32() -> candle_core::Result<()> {
    use candle_core::{DType, Device};
    use gaussvla_model::checkpoint::{policy_from_weights, policy_from_weights_as};
    use gaussvla_model::init::initial_weights;
    use gaussvla_model::synthetic::{random_inputs, random_normal};
    let dev = Device::Cpu;
    for set in [&[][..], &["visual_tokens=flat2d"], &["gst_frame=world", "proprio_dim=3"]] {
        let mut cfg = gaussvla_model::GaussVlaConfig::tiny();
        cfg.set_all(&set.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        let weights = initial_weights(&cfg, 0, &dev)?;
        let inputs = random_inputs(&cfg, 2, 1, &dev)?;
        let noise = random_normal(&[2, cfg.horizon, cfg.action_dim], 2, &dev)?;
        let f32_actions = policy_from_weights(&cfg, &weights, &dev).unwrap().sample(&inputs, &noise)?;
        let model = policy_from_weights_as(&cfg, &weights, &dev, DType::BF16).unwrap();
        assert_eq!(model.dtype(), DType::BF16);
        let bf16_actions = model.sample(&inputs, &noise)?;
        assert_eq!(bf16_actions.dtype(), DType::F32);
        let diff = (&bf16_actions - &f32_actions)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        let scale = f32_actions.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?.max(1.0);
        assert!(diff / scale < 5e-2, "{set:?}: bf16 against f32 {diff} (scale {scale})");
    }
    Ok(())
}
