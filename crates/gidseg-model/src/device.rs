//! The device the network runs on (`--device cpu|cuda[:N]`), and which implementation of its hot ops runs there.
//!
//! On the CPU the network's hot ops (the EdgeConv tail, gather-max, LeakyReLU, the kNN graphs) are
//! fused kernels in plain Rust. On any other device they are candle's own tensor ops, so that a GPU
//! run keeps its tensors on the GPU. [`with_generic_ops`] makes the calling thread take the generic
//! path on the CPU too, which is how the tests check it against the fused one without a GPU.

use crate::error::ModelError;
use candle_core::Device;
use std::cell::Cell;

thread_local! {
    static GENERIC: Cell<bool> = const { Cell::new(false) };
}

/// The device `spec` names: `cpu`, `cuda` (the first GPU) or `cuda:N`.
pub fn parse(spec: &str) -> Result<Device, ModelError> {
    let spec = spec.trim();
    if spec == "cpu" {
        return Ok(Device::Cpu);
    }
    let ordinal = match spec.strip_prefix("cuda") {
        Some("") => 0,
        Some(rest) => match rest.strip_prefix(':').and_then(|n| n.parse::<usize>().ok()) {
            Some(n) => n,
            None => return Err(ModelError::Config(format!("--device {spec}: expected cpu, cuda or cuda:N"))),
        },
        None => return Err(ModelError::Config(format!("--device {spec}: expected cpu, cuda or cuda:N"))),
    };
    if !cfg!(feature = "cuda") {
        return Err(ModelError::Config(format!(
            "--device {spec}: this gidseg was built without the `cuda` feature; build it with \
             `cargo build --release --features cuda` (scripts/cuda-build.sh fetches nvcc and the CUDA headers)"
        )));
    }
    Device::new_cuda(ordinal).map_err(|e| ModelError::Config(format!("--device {spec}: cannot open the GPU: {e}")))
}

/// `cpu` or `cuda:N`, as [`parse`] reads it.
pub fn name(device: &Device) -> String {
    match device.location() {
        candle_core::DeviceLocation::Cpu => "cpu".into(),
        candle_core::DeviceLocation::Cuda { gpu_id } => format!("cuda:{gpu_id}"),
        candle_core::DeviceLocation::Metal { gpu_id } => format!("metal:{gpu_id}"),
    }
}

/// Whether the fused CPU kernels run for tensors on `device` (else candle's own ops).
pub fn fused_ops(device: &Device) -> bool {
    device.is_cpu() && !GENERIC.with(Cell::get)
}

/// Runs `f` with the calling thread on the generic path (candle's own ops, as on a GPU) even on the
/// CPU. Only this thread: work `f` hands to other threads takes the fused path.
pub fn with_generic_ops<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            GENERIC.with(|g| g.set(self.0));
        }
    }
    let _restore = Restore(GENERIC.with(|g| g.replace(true)));
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_or_say_what_is_wrong() {
        assert!(parse("cpu").unwrap().is_cpu());
        assert_eq!(name(&parse(" cpu ").unwrap()), "cpu");
        for bad in ["gpu", "cuda:", "cuda:x", "cuda0", ""] {
            let e = parse(bad).unwrap_err().to_string();
            assert!(e.contains("expected cpu, cuda or cuda:N"), "{bad}: {e}");
        }
        if !cfg!(feature = "cuda") {
            let e = parse("cuda:1").unwrap_err().to_string();
            assert!(e.contains("without the `cuda` feature"), "{e}");
        }
    }

    #[test]
    fn the_generic_path_is_scoped_to_the_thread_and_the_call() {
        assert!(fused_ops(&Device::Cpu));
        let inner = with_generic_ops(|| {
            let other = std::thread::spawn(|| fused_ops(&Device::Cpu)).join().unwrap();
            (fused_ops(&Device::Cpu), other)
        });
        assert_eq!(inner, (false, true));
        assert!(fused_ops(&Device::Cpu));
        let _ = std::panic::catch_unwind(|| with_generic_ops(|| panic!("inside")));
        assert!(fused_ops(&Device::Cpu), "restored after a panic");
    }
}
