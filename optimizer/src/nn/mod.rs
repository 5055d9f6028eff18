//! Neural networks on candle: every trained network (critics, actors, PG
//! offspring, PeVFAs, representations) is built from [`mlp::Mlp`] as a
//! candle module, its losses are candle graphs, and its gradients come
//! from candle's autograd.
//!
//! * [`mlp`]: the MLP architecture and the network as a `Module`;
//! * [`conv`]: the conv policy for image observations (its convolutions
//!   unfolded onto the same products);
//! * [`ops`]: the two products networks are made of (`matmul`, `dense`),
//!   and `cat_columns`;
//! * [`activation`]: the nonlinearities and their element-wise kernels;
//! * [`params`]: flat parameter vectors <-> candle tensors, in one place;
//! * [`adam`]: Adam, its checkpointed state and its step;
//! * [`stacked`]: `n` same-shaped MLPs as one (gathered, narrowed,
//!   with a shared-suffix head), for the paths off the CPU;
//! * [`count`]: FLOPs and candle ops done so far, for benchmarks;
//! * [`device`]: cpu or cuda (`cuda_tests`: the CUDA path against the
//!   CPU, on a GPU host).
//!
//! # Threading
//!
//! Networks here are small (hidden 64 to 256) and many (twin critics, 20
//! CCQD representations, dozens of PG offspring), so the rule is: every
//! matrix product runs on one thread, and whole independent networks run
//! side by side on rayon's global pool (as many threads as cores, or
//! `RAYON_NUM_THREADS`). Algorithms only say which networks are
//! independent (`rayon::join`, `par_iter`); they never pick thread counts.
//!
//! candle's own CPU matmul would split each product over
//! `RAYON_NUM_THREADS` threads (it reads the variable on every call), and
//! on 2 cores two threads inside each small product measured 1.6x slower
//! than one thread per network (`../shared/peers/candle/`). So on the CPU
//! the products are [`ops::matmul`] and [`ops::dense`], custom candle ops
//! that call `gemm` with no internal parallelism: products stay on one
//! thread whatever the environment says, and results do not depend on the
//! thread count. Code here does not call `Tensor::matmul` on CPU tensors.

pub mod activation;
pub mod adam;
pub mod conv;
pub mod count;
#[cfg(test)]
mod cuda_tests;
pub mod device;
pub mod mlp;
pub mod ops;
pub mod params;
pub mod stacked;

pub use activation::Activation;
pub use adam::{Adam, Trainable};
pub use device::DeviceKind;
pub use mlp::{Mlp, MlpNet};
pub use params::{constants, Param, ParamSet, Shapes};
