//! Sampling whose Euler steps replay as one CUDA graph (docs/gpu.md#cuda-graphs).
//!
//! At batch 1 the 10 Euler steps of [`GaussVla::sample`] are hundreds of small kernels, and on a
//! GPU their launches cost more than their work. A CUDA graph records the launches once and
//! replays them all with one. A graph replays fixed device addresses, so a [`GraphSampler`] owns
//! the buffers the steps read (the observation cache and the noise) and the one they write (the
//! actions). Each call encodes its observation eagerly ([`GaussVla::observe`]: the GST's rays
//! read the intrinsics on the host), copies the cache and the noise into those buffers, replays
//! the graph and copies the actions out.
//!
//! Without a GPU there is nothing to capture: [`GraphSampler::sample`] then runs the recorded
//! steps eagerly over the same buffers, which is how the tests check, on the CPU, that the
//! buffers hold everything the steps read.

use candle_core::{DType, Device, Result, Tensor};

use crate::ops::copy::{copy_into, storage_address};
use crate::policy::{GaussVla, ObservationCache, PolicyInputs};

/// A sampler recorded for one batch size of one policy.
pub struct GraphSampler {
    /// The policy whose weights the graph reads (a handle: the weights are shared, not copied).
    policy: GaussVla,
    /// The buffers the recorded steps read: the observation cache and the f32 noise (B, H, d_a).
    obs: ObservationCache,
    noise: Tensor,
    /// The buffer they write: the actions (B, H, d_a), f32.
    actions: Tensor,
    #[cfg(feature = "cuda")]
    graph: Option<captured::Graph>,
}

impl GraphSampler {
    /// Records the sampler for the batch size of `inputs` and `noise`, whose observation fills
    /// its buffers first. On a GPU it then runs the Euler steps once eagerly (loading every
    /// kernel and putting every small host constant into candle's capture cache) and captures
    /// them.
    pub fn new(policy: &GaussVla, inputs: &PolicyInputs, noise: &Tensor) -> Result<Self> {
        // The buffers are the sampler's own: deep copies, so no caller's tensor is written.
        let owned = |t: &Tensor| t.copy();
        let inputs = PolicyInputs {
            semantic: owned(&inputs.semantic)?,
            depth: owned(&inputs.depth)?,
            intrinsics: owned(&inputs.intrinsics)?,
            language: owned(&inputs.language)?,
            proprio: inputs.proprio.as_ref().map(owned).transpose()?,
            extrinsics: inputs.extrinsics.as_ref().map(owned).transpose()?,
        };
        let obs = policy.observe(&inputs)?;
        let noise = noise.to_dtype(DType::F32)?.copy()?;
        let actions = Tensor::zeros(noise.shape(), DType::F32, noise.device())?;
        #[cfg_attr(not(feature = "cuda"), allow(unused_mut))]
        let mut sampler = Self {
            policy: policy.clone(),
            obs,
            noise,
            actions,
            #[cfg(feature = "cuda")]
            graph: None,
        };
        #[cfg(feature = "cuda")]
        if let Device::Cuda(dev) = sampler.noise.device().clone() {
            let graph = captured::Graph::capture(&dev, || sampler.run_steps())?;
            sampler.graph = Some(graph);
        }
        Ok(sampler)
    }

    /// The batch size it was recorded for (its noise buffer's).
    pub fn batch(&self) -> usize {
        self.noise.dims()[0]
    }

    /// Whether the steps replay as a captured CUDA graph (false on the CPU, where they run
    /// eagerly over the same buffers).
    pub fn captured(&self) -> bool {
        #[cfg(feature = "cuda")]
        return self.graph.is_some();
        #[cfg(not(feature = "cuda"))]
        false
    }

    /// Actions (B, H, d_a) for `inputs` from `noise`, as [`GaussVla::sample`] gives them.
    pub fn sample(&mut self, inputs: &PolicyInputs, noise: &Tensor) -> Result<Tensor> {
        if noise.dim(0)? != self.batch() {
            candle_core::bail!(
                "graph sampler: recorded for batch {}, asked for batch {}",
                self.batch(),
                noise.dim(0)?
            );
        }
        let obs = self.policy.observe(inputs)?;
        self.refill(&obs, &noise.to_dtype(DType::F32)?)?;
        #[cfg(feature = "cuda")]
        if let Some(graph) = &self.graph {
            graph.launch()?;
            return self.actions.copy();
        }
        self.run_steps()?;
        self.actions.copy()
    }

    /// Copies an observation's cache and a noise into the buffers the steps read.
    fn refill(&self, obs: &ObservationCache, noise: &Tensor) -> Result<()> {
        let (mine, theirs) = (self.obs.velocity_buffers(), obs.velocity_buffers());
        if mine.len() != theirs.len() {
            candle_core::bail!(
                "graph sampler: the observation cache has {} tensors, the recorded one {}",
                theirs.len(),
                mine.len()
            );
        }
        // Views of one storage (x and z of the first layer's rows) are copied once.
        let mut copied = Vec::new();
        for ((name, dst), (_, src)) in mine.into_iter().zip(theirs) {
            let at = storage_address(dst);
            if !copied.contains(&at) {
                copy_into(dst, src, name)?;
                copied.push(at);
            }
        }
        copy_into(&self.noise, noise, "noise")
    }

    /// The recorded work: the Euler steps over the buffers, their result into `actions`.
    fn run_steps(&self) -> Result<()> {
        let actions = self.policy.sample_observed(&self.obs, &self.noise)?;
        copy_into(&self.actions, &actions, "actions")
    }
}

/// Whether `device` can capture graphs (a CUDA device in a build with the `cuda` feature).
pub fn can_capture(device: &Device) -> bool {
    cfg!(feature = "cuda") && device.is_cuda()
}

#[cfg(feature = "cuda")]
mod captured {
    use candle_core::cuda_backend::cudarc::driver::{sys, CudaGraph};
    use candle_core::cuda_backend::WrapErr;
    use candle_core::{CudaDevice, Result};

    /// A captured and instantiated graph.
    pub struct Graph(CudaGraph);

    // SAFETY: a graph's executable may be launched from any thread that binds its context,
    // which `CudaGraph::launch` does; the sampler holding it is used by one thread at a time
    // (`&mut self`), as the server's inference thread does.
    unsafe impl Send for Graph {}

    impl Graph {
        /// Runs `steps` once eagerly, then captures it on candle's stream. The eager run and
        /// the capture both use candle's host-upload cache: host constants of up to 4 KiB
        /// (layout parameters, small tables) uploaded in the eager run are copied from the
        /// device in the capture, where an upload from the host is not allowed.
        pub fn capture(dev: &CudaDevice, mut steps: impl FnMut() -> Result<()>) -> Result<Self> {
            let _cache = dev.enable_cuda_graph_htod_cache();
            steps()?;
            let stream = dev.cuda_stream();
            stream.synchronize().w()?;
            stream.begin_capture(sys::CUstreamCaptureMode::CU_STREAM_CAPTURE_MODE_RELAXED).w()?;
            let recorded = steps();
            // The capture is ended whatever the steps returned, so the stream is usable after.
            // Memory the steps allocate and keep is the graph's, freed at each relaunch.
            let flags = sys::CUgraphInstantiate_flags::CUDA_GRAPH_INSTANTIATE_FLAG_AUTO_FREE_ON_LAUNCH;
            let graph = stream.end_capture(flags);
            // A step that failed is the cause of the capture's failure: report it first.
            recorded?;
            let Some(graph) = graph.w()? else {
                candle_core::bail!("graph sampler: the capture recorded nothing");
            };
            graph.upload().w()?;
            Ok(Self(graph))
        }

        pub fn launch(&self) -> Result<()> {
            self.0.launch().w()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::policy_from_weights;
    use crate::init::initial_weights;
    use crate::synthetic::{random_inputs, random_normal};
    use crate::GaussVlaConfig;

    fn max_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    /// The recorded sampler gives exactly the eager sampler's actions for observations other
    /// than the one it was recorded with: its buffers hold everything the Euler steps read.
    #[test]
    fn recorded_sampler_matches_eager_sampling_on_new_observations() -> crate::Result<()> {
        let dev = Device::Cpu;
        let with = |f: &dyn Fn(&mut GaussVlaConfig)| {
            let mut c = GaussVlaConfig::tiny();
            f(&mut c);
            c
        };
        // The observation caches of every variant: GST with DA-CoT, with the robot state, and
        // flat patch tokens without DA-CoT (no reasoning tokens to refill).
        for cfg in [
            GaussVlaConfig::tiny(),
            with(&|c| c.proprio_dim = 3),
            with(&|c| {
                c.visual_tokens = crate::VisualTokens::Flat2d;
                c.dacot = crate::Switch::OFF;
            }),
        ] {
            let model = policy_from_weights(&cfg, &initial_weights(&cfg, 0, &dev)?, &dev)?;
            let shape = [1, cfg.horizon, cfg.action_dim];
            let first = random_inputs(&cfg, 1, 1, &dev)?;
            let mut sampler = GraphSampler::new(&model, &first, &random_normal(&shape, 1, &dev)?)?;
            assert!(!sampler.captured() && sampler.batch() == 1);
            for seed in 2..4 {
                let inputs = random_inputs(&cfg, 1, seed, &dev)?;
                let noise = random_normal(&shape, seed + 10, &dev)?;
                let eager = model.sample(&inputs, &noise)?;
                let recorded = sampler.sample(&inputs, &noise)?;
                assert_eq!(max_diff(&recorded, &eager)?, 0.0, "seed {seed}");
                // The recorded observation's actions differ: the buffers were refilled.
                assert!(max_diff(&eager, &model.sample(&first, &noise)?)? > 1e-4);
            }
            let e = sampler.sample(
                &random_inputs(&cfg, 2, 5, &dev)?,
                &random_normal(&[2, shape[1], shape[2]], 0, &dev)?,
            );
            assert!(e.unwrap_err().to_string().contains("recorded for batch 1, asked for batch 2"));
        }
        Ok(())
    }
}
