//! Where networks train: `cpu` (the default) or `cuda`.

use serde::{Deserialize, Serialize};

/// The device of a run's networks (`device` in the run config, `--device`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    #[default]
    Cpu,
    Cuda,
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "device = \"cuda\": ccqd has no CUDA support yet (networks train on the CPU only); use device = \"cpu\" (the default)"
    )]
    NotBuilt,
}

impl DeviceKind {
    /// Whether this build can open the device.
    pub fn check(self) -> Result<(), DeviceError> {
        match self {
            DeviceKind::Cpu => Ok(()),
            DeviceKind::Cuda => Err(DeviceError::NotBuilt),
        }
    }

    /// The candle device.
    pub fn open(self) -> Result<candle_core::Device, DeviceError> {
        self.check()?;
        Ok(candle_core::Device::Cpu)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cuda_is_refused_with_a_clear_error_in_a_build_without_it() {
        assert!(DeviceKind::Cpu.open().unwrap().is_cpu());
        let e = DeviceKind::Cuda.open().unwrap_err().to_string();
        assert!(e.contains("no CUDA support") && e.contains("cpu"), "{e}");
    }
}
