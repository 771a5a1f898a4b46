//! Choosing a burn device by name.

use crate::error::{Result, RuntimeError};
use burn::prelude::Device;

/// The backends this build has, by name.
pub fn available() -> Vec<&'static str> {
    let mut v = vec!["flex"];
    if cfg!(feature = "ndarray") {
        v.push("ndarray");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// A device by backend name (`flex`, the default CPU backend; `ndarray` and
/// `wgpu` when built with those features).
pub fn by_name(name: &str) -> Result<Device> {
    match name {
        "flex" | "cpu" => Ok(Device::flex()),
        #[cfg(feature = "ndarray")]
        #[allow(
            deprecated,
            reason = "burn-ndarray is deprecated upstream; kept as the owner named it"
        )]
        "ndarray" => Ok(Device::ndarray()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(Default::default())),
        other => Err(RuntimeError::Input(format!(
            "unknown backend `{other}`; this build has {}",
            available().join(", ")
        ))),
    }
}
