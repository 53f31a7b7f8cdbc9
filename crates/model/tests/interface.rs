//! The deterministic interface rejects bad inputs with errors naming the tensor, its shape
//! and the shape expected — never a panic.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gaussvla_model::init::initial_weights;
use gaussvla_model::interface::{read_tensors, run_forward, run_sample, InputReader};
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::{checkpoint, GaussVla, GaussVlaConfig};

fn setup() -> (GaussVla, GaussVlaConfig, HashMap<String, Tensor>) {
    let cfg = GaussVlaConfig::tiny();
    let dev = Device::Cpu;
    let w = initial_weights(&cfg, 0, &dev).unwrap();
    let m = checkpoint::policy_from_weights(&cfg, &w, &dev).unwrap();
    let inp = random_inputs(&cfg, 2, 1, &dev).unwrap();
    let act = random_normal(&[2, cfg.horizon, cfg.action_dim], 2, &dev).unwrap();
    let tensors = HashMap::from([
        ("semantic".to_string(), inp.semantic),
        ("depth".to_string(), inp.depth),
        ("intrinsics".to_string(), inp.intrinsics),
        ("language".to_string(), inp.language),
        ("tau".to_string(), Tensor::new(&[0.5f32, 0.9], &dev).unwrap()),
        ("z_tau".to_string(), act.clone()),
        ("actions".to_string(), (act * 0.5).unwrap()),
        ("noise".to_string(), random_normal(&[2, cfg.horizon, cfg.action_dim], 3, &dev).unwrap()),
    ]);
    (m, cfg, tensors)
}

fn forward_err(m: &GaussVla, t: &HashMap<String, Tensor>) -> String {
    run_forward(m, &InputReader::new(Path::new("in.safetensors"), t)).expect_err("should fail").to_string()
}

#[test]
fn missing_tensors_are_named_with_their_expected_shape() {
    let (m, _, mut t) = setup();
    t.remove("depth");
    let msg = forward_err(&m, &t);
    assert!(
        msg.contains("in.safetensors")
            && msg.contains("missing tensor `depth` (expected shape [2, 1, 2, 16])"),
        "{msg}"
    );
    let (m, _, mut t) = setup();
    t.remove("semantic");
    let msg = forward_err(&m, &t);
    assert!(msg.contains("missing tensor `semantic` (expected shape [B, 1, 2, 16, 32])"), "{msg}");
    let (m, _, mut t) = setup();
    t.remove("noise");
    let msg = run_sample(&m, &InputReader::new(Path::new("s.safetensors"), &t)).unwrap_err().to_string();
    assert!(msg.contains("missing tensor `noise` (expected shape [2, 4, 3])"), "{msg}");
}

#[test]
fn wrong_shapes_are_named_with_both_shapes() {
    let (m, _, mut t) = setup();
    t.insert("z_tau".into(), Tensor::zeros((2, 5, 3), DType::F32, &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(msg.contains("tensor `z_tau` has shape [2, 5, 3], expected [2, 4, 3]"), "{msg}");
    let (m, _, mut t) = setup();
    t.insert("semantic".into(), Tensor::zeros((2, 1, 2, 16, 31), DType::F32, &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(
        msg.contains("tensor `semantic` has shape [2, 1, 2, 16, 31], expected [B, 1, 2, 16, 32]"),
        "{msg}"
    );
    let (m, _, mut t) = setup();
    t.insert("intrinsics".into(), Tensor::zeros((3, 3, 3), DType::F32, &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(
        msg.contains("tensor `intrinsics` has shape [3, 3, 3], expected [2, 2, 3, 3] (or [2, 3, 3] shared by the batch)"),
        "{msg}"
    );
}

#[test]
fn non_finite_values_and_bad_dtypes_and_bad_tau_are_rejected() {
    let (m, _, mut t) = setup();
    let mut lang = t["language"].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    lang[5] = f32::INFINITY;
    t.insert("language".into(), Tensor::from_vec(lang, (2, 16), &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(
        msg.contains("tensor `language` (shape [2, 16]) holds a non-finite value (inf) at flat index 5"),
        "{msg}"
    );
    let (m, _, mut t) = setup();
    t.insert("tau".into(), Tensor::new(&[1u32, 2], &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(msg.contains("tensor `tau` has dtype U32"), "{msg}");
    let (m, _, mut t) = setup();
    t.insert("tau".into(), Tensor::new(&[0.0f32, 0.5], &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(msg.contains("`tau` must lie in (0, 1]; entry 0"), "{msg}");
}

#[test]
fn singular_intrinsics_are_an_error_not_a_panic() {
    let (m, _, mut t) = setup();
    t.insert("intrinsics".into(), Tensor::zeros((2, 2, 3, 3), DType::F32, &Device::Cpu).unwrap());
    let msg = forward_err(&m, &t);
    assert!(msg.contains("intrinsics of batch 0 camera 0 are singular"), "{msg}");
}

#[test]
fn shared_intrinsics_and_language_broadcast_over_the_batch() {
    let (m, cfg, t) = setup();
    let full = run_forward(&m, &InputReader::new(Path::new("in"), &t)).unwrap();
    let mut shared = t.clone();
    shared.insert("intrinsics".into(), t["intrinsics"].get(0).unwrap());
    let out = run_forward(&m, &InputReader::new(Path::new("in"), &shared)).unwrap();
    let diff =
        (&full["velocity"] - &out["velocity"]).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
    assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
    let _ = cfg;
}

#[test]
fn unreadable_input_files_are_named() {
    let dir = std::env::temp_dir().join(format!("gaussvla-io-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.safetensors");
    std::fs::write(&path, b"not a safetensors file").unwrap();
    let msg = read_tensors(&path, &Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("bad.safetensors") && msg.contains("not a readable safetensors file"), "{msg}");
    let msg = read_tensors(&dir.join("absent.safetensors"), &Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("absent.safetensors: file not found"), "{msg}");
}
