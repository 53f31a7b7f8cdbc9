//! The compute device from a command line's `--device cpu|cuda[:N]`.
//!
//! CUDA needs a binary built with the `cuda` cargo feature (`scripts/build-cuda.sh`,
//! docs/gpu.md); without it `cuda` is refused with an error that says so.

use candle_core::Device;

/// Whether this build has candle's CUDA backend and the CUDA kernels of [`crate::ops`].
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

/// What a `--device` value names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) => n.parse::<usize>().map(Self::Cuda).map_err(|_| {
                    format!("device `{s}`: the CUDA ordinal must be a non-negative integer, as in cuda:0")
                }),
                None => Err(format!("device `{s}`: expected cpu, cuda or cuda:N")),
            },
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device. `cuda` in a build without the feature, or with no usable GPU, is an
    /// error naming the cause.
    pub fn open(self) -> Result<Device, String> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => {
                if !CUDA_BUILT {
                    return Err(format!(
                        "device cuda:{n}: this gaussvla was built without CUDA; build the CUDA binary with \
                         scripts/build-cuda.sh (cargo's `cuda` feature, docs/gpu.md)"
                    ));
                }
                Device::new_cuda(n).map_err(|e| {
                    format!(
                        "device cuda:{n}: {e} (is the NVIDIA driver loaded, and are libcublas/libcurand/libnvrtc \
                         of CUDA 13 on LD_LIBRARY_PATH? docs/gpu.md)"
                    )
                })
            }
        }
    }
}

/// Parses and opens a `--device` value.
pub fn open(spec: &str) -> Result<Device, String> {
    spec.parse::<DeviceSpec>()?.open()
}

/// How a device is written in reports: `cpu` or `cuda:N`.
pub fn name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_form_and_refuses_the_rest() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        assert!("cuda:-1".parse::<DeviceSpec>().unwrap_err().contains("ordinal"));
        assert!("tpu".parse::<DeviceSpec>().unwrap_err().contains("expected cpu, cuda or cuda:N"));
        assert_eq!(open("cpu").map(|d| d.is_cpu()), Ok(true));
    }

    #[test]
    #[cfg(not(feature = "cuda"))]
    fn cuda_without_the_feature_names_the_feature_and_the_script() {
        let e = open("cuda:0").unwrap_err();
        assert!(e.contains("scripts/build-cuda.sh") && e.contains("`cuda` feature"), "{e}");
    }
}
