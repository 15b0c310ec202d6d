//! The DINO-CVA policy: the frozen DINOv2 encoder, the trainable head,
//! checkpoints, the cached-keys decomposition and the real-time engine. Also
//! the libtorch the binary is linked with (`cathnav doctor`).

pub mod checkpoint;
pub mod encoder;
pub mod engine;
pub mod error;
pub mod fast;
pub mod head;
pub mod kernel;
pub mod names;

pub use checkpoint::{Policy, PolicyToml, StateStats};
pub use encoder::{Encoder, EncoderConfig, EncoderSource};
pub use engine::{Answer, EngineCore, EngineSettings, PlanRate, PolicyEngine, Precision};
pub use error::PolicyError;
pub use head::{Head, HeadConfig};

use serde::Serialize;

/// What libtorch this binary runs on.
#[derive(Clone, Debug, Serialize)]
pub struct LibtorchInfo {
    /// Where the build found libtorch (the binary's rpath points there).
    pub lib_dir: Option<&'static str>,
    pub cuda: bool,
    pub threads: i32,
    /// A small matrix product computed through libtorch, to prove it loads.
    pub check: f64,
}

pub fn libtorch_info() -> LibtorchInfo {
    let a = tch::Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
    let check = a.matmul(&a).sum(tch::Kind::Double).double_value(&[]);
    LibtorchInfo { lib_dir: option_env!("CATHNAV_LIBTORCH_LIB"), cuda: tch::Cuda::is_available(), threads: tch::get_num_threads(), check }
}

#[cfg(test)]
mod tests {
    #[test]
    fn libtorch_loads_and_computes() {
        // [[1,2],[3,4]]^2 = [[7,10],[15,22]], sum 54
        assert_eq!(super::libtorch_info().check, 54.0);
    }
}
