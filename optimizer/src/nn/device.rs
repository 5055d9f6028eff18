//! Where networks train: `cpu` (the default), `cuda` or `cuda-tf32`.
//!
//! The CUDA devices need a build with `--features cuda` (candle's CUDA
//! backend; `scripts/build-cuda.sh`). Every other line of the crate is the
//! same in both builds: the tensor's device picks each op's path (see
//! [`super::ops`]), so a default build refuses `cuda` here and nowhere else.

use serde::{Deserialize, Serialize};

/// The device of a run's networks (`device` in the run config, `--device`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceKind {
    #[default]
    Cpu,
    /// The first CUDA GPU (`CUDA_VISIBLE_DEVICES` picks which), with f32
    /// products in f32.
    Cuda,
    /// As `cuda`, with f32 products on TF32 tensor cores: faster, with about
    /// 10 bits of mantissa in the products' inputs, so results move.
    CudaTf32,
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "device = \"{0}\": this ccqd was built without CUDA (the default build trains on the CPU); build it with `--features cuda` (scripts/build-cuda.sh, CONTRIBUTING.md \"The CUDA path\"), or use device = \"cpu\" (the default)"
    )]
    NotBuilt(&'static str),
    #[error("device = \"{name}\": could not open CUDA device 0: {message}")]
    Open { name: &'static str, message: String },
}

impl DeviceKind {
    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DeviceKind::Cpu => "cpu",
            DeviceKind::Cuda => "cuda",
            DeviceKind::CudaTf32 => "cuda-tf32",
        }
    }

    /// The kind a config or command line names (`cpu`, `cuda`, `cuda-tf32`).
    pub fn from_name(name: &str) -> Option<Self> {
        [DeviceKind::Cpu, DeviceKind::Cuda, DeviceKind::CudaTf32]
            .into_iter()
            .find(|d| d.name() == name)
    }

    /// Whether the device can be opened here: by this build, and (for CUDA)
    /// on this machine.
    pub fn check(self) -> Result<(), DeviceError> {
        self.open().map(|_| ())
    }

    /// The candle device.
    pub fn open(self) -> Result<candle_core::Device, DeviceError> {
        if self == DeviceKind::Cpu {
            return Ok(candle_core::Device::Cpu);
        }
        if !candle_core::utils::cuda_is_available() {
            return Err(DeviceError::NotBuilt(self.name()));
        }
        // candle holds this per process, not per device: a process trains
        // on one CUDA device kind at a time.
        candle_core::cuda::set_gemm_reduced_precision_f32(self == DeviceKind::CudaTf32);
        let open = || -> candle_core::Result<candle_core::Device> {
            let dev = candle_core::Device::new_cuda(0)?;
            // One kernel and one read back: a driver too old for the build's
            // kernels fails here, before a run starts, not at its first step.
            candle_core::Tensor::ones(4, candle_core::DType::F32, &dev)?
                .sum_all()?
                .to_scalar::<f32>()?;
            Ok(dev)
        };
        open().map_err(|e| DeviceError::Open {
            name: self.name(),
            // The driver's reason, without the backtrace candle may add.
            message: match e {
                candle_core::Error::WithBacktrace { inner, .. } => inner.to_string(),
                e => e.to_string(),
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cpu_opens_and_names_round_trip() {
        assert!(DeviceKind::Cpu.open().unwrap().is_cpu());
        for d in [DeviceKind::Cpu, DeviceKind::Cuda, DeviceKind::CudaTf32] {
            let toml = format!("device = \"{}\"", d.name());
            #[derive(Deserialize)]
            struct C {
                device: DeviceKind,
            }
            assert_eq!(toml::from_str::<C>(&toml).unwrap().device, d);
            assert_eq!(DeviceKind::from_name(d.name()), Some(d));
        }
        assert_eq!(DeviceKind::from_name("gpu"), None);
    }

    /// Without a GPU both builds refuse: the default one because it has no
    /// CUDA, the CUDA one because the driver finds no device.
    #[test]
    fn cuda_without_a_gpu_is_refused_with_a_clear_error() {
        if candle_core::Device::new_cuda(0).is_ok() {
            return; // a GPU host: `cuda_tests` checks the device instead
        }
        for d in [DeviceKind::Cuda, DeviceKind::CudaTf32] {
            let e = d.open().unwrap_err().to_string();
            match candle_core::utils::cuda_is_available() {
                false => assert!(
                    e.contains("built without CUDA") && e.contains("--features cuda"),
                    "{e}"
                ),
                true => assert!(e.contains("could not open CUDA device 0"), "{e}"),
            }
            assert!(e.contains(&format!("device = \"{}\"", d.name())), "{e}");
        }
    }
}
