//! Fully connected networks with hand-written forward and backward passes on batches of
//! points: any layer sizes, a hidden activation (ReLU, Softplus, ...), an output activation
//! (linear by default). Products go through [`crate::gemm_util::sgemm`] (an AVX-512 kernel for
//! these skinny shapes where the CPU has it, else the `gemm` crate) on row blocks of
//! [`BLOCK_ROWS`] points, blocks spread over rayon threads; every operand is row-major (the
//! backward keeps a transposed copy of the weights for the input gradient); every buffer lives
//! in an [`MlpWorkspace`] that is reused across calls, so the steady state allocates nothing.
//!
//! Layout: the parameters are one flat vector, layer after layer, each layer's weight matrix
//! `W` (`fan_in x fan_out`, row-major, so `y = x W + b` is a plain product on row-major
//! batches) followed by its bias. The weight-gradient sums are accumulated per fixed group of
//! row blocks and reduced in group order, so results do not depend on the thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::gemm_util::{sgemm, Strides};

/// Rows (points) per block: a block's activations (`BLOCK_ROWS x width` floats) stay in L1/L2,
/// and the per-ray semantic heads (128-256 rays a batch) still split over two threads.
pub const BLOCK_ROWS: usize = 128;

/// Weight-gradient accumulators: at most this many groups of blocks, whatever the thread count.
const MAX_GROUPS: usize = 16;

/// Most layers a network may have (the field's are shallow; the bound keeps per-call
/// bookkeeping on the stack).
pub const MAX_LAYERS: usize = 16;

/// Errors of the MLPs.
#[derive(Debug, thiserror::Error)]
pub enum MlpError {
    #[error("bad MLP configuration: {0}")]
    BadConfig(String),
    #[error("{what}: expected {expected} floats, got {got}")]
    WrongLength {
        what: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("MLP parameter {index} is not finite")]
    NonFiniteParam { index: usize },
    #[error("backward called for {got} rows but the workspace holds a forward pass of {expected} rows of this network")]
    StaleWorkspace { expected: usize, got: usize },
}

/// An element-wise activation. Derivatives are taken from the activation's OUTPUT, so a
/// forward pass only has to keep post-activations.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Activation {
    Identity,
    Relu,
    /// `ln(1 + exp(beta x)) / beta`, linear above `beta x > 20` for stability.
    Softplus {
        beta: f32,
    },
    Sigmoid,
}

impl Activation {
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Softplus { beta } => {
                let bx = beta * x;
                if bx > 20.0 {
                    x
                } else {
                    bx.exp().ln_1p() / beta
                }
            }
            Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
        }
    }

    /// `f'(x)` expressed through `y = f(x)`.
    #[inline(always)]
    pub fn derivative_from_output(self, y: f32) -> f32 {
        match self {
            Activation::Identity => 1.0,
            Activation::Relu => {
                if y > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            // sigmoid(beta x) = 1 - exp(-beta y)
            Activation::Softplus { beta } => -(-beta * y).exp_m1(),
            Activation::Sigmoid => y * (1.0 - y),
        }
    }
}

/// The shape of a network: `dims = [input, hidden..., output]` (at least two entries; two
/// entries make a single linear layer).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    pub dims: Vec<usize>,
    pub hidden_activation: Activation,
    pub output_activation: Activation,
}

impl MlpConfig {
    /// ReLU hidden layers, linear output.
    pub fn relu(dims: &[usize]) -> Self {
        MlpConfig {
            dims: dims.to_vec(),
            hidden_activation: Activation::Relu,
            output_activation: Activation::Identity,
        }
    }

    pub fn validate(&self) -> Result<(), MlpError> {
        if self.dims.len() < 2 {
            return Err(MlpError::BadConfig(format!(
                "dims {:?}: need at least input and output",
                self.dims
            )));
        }
        if self.dims.len() > MAX_LAYERS + 1 {
            return Err(MlpError::BadConfig(format!(
                "{} layers (at most {MAX_LAYERS})",
                self.dims.len() - 1
            )));
        }
        if self.dims.iter().any(|&d| d == 0 || d > 1 << 16) {
            return Err(MlpError::BadConfig(format!(
                "dims {:?}: every width must be in 1..=65536",
                self.dims
            )));
        }
        for act in [self.hidden_activation, self.output_activation] {
            if let Activation::Softplus { beta } = act {
                if !(beta.is_finite() && beta > 0.0) {
                    return Err(MlpError::BadConfig(format!("softplus beta = {beta}")));
                }
            }
        }
        Ok(())
    }

    pub fn num_layers(&self) -> usize {
        self.dims.len() - 1
    }

    pub fn num_params(&self) -> usize {
        self.dims.windows(2).map(|w| w[0] * w[1] + w[1]).sum()
    }

    /// Multiply-adds times two of one forward pass per point.
    pub fn forward_flops_per_point(&self) -> usize {
        self.dims.windows(2).map(|w| 2 * w[0] * w[1]).sum()
    }

    /// Flops of forward + backward per point, with the input gradient: three products per layer.
    pub fn train_flops_per_point(&self) -> usize {
        3 * self.forward_flops_per_point()
    }
}

/// Where one layer's parameters live in the flat vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerSlot {
    pub fan_in: usize,
    pub fan_out: usize,
    /// Offset of `W` (`fan_in x fan_out`, row-major).
    pub weight: usize,
    /// Offset of the bias (`fan_out`).
    pub bias: usize,
}

/// A network and its parameters.
#[derive(Clone, Debug)]
pub struct Mlp {
    config: MlpConfig,
    layers: Vec<LayerSlot>,
    params: Vec<f32>,
}

fn slots(config: &MlpConfig) -> Vec<LayerSlot> {
    let mut off = 0;
    config
        .dims
        .windows(2)
        .map(|w| {
            let s = LayerSlot {
                fan_in: w[0],
                fan_out: w[1],
                weight: off,
                bias: off + w[0] * w[1],
            };
            off += w[0] * w[1] + w[1];
            s
        })
        .collect()
}

impl Mlp {
    /// Seeded initialisation, biases zero: layers followed by ReLU/Softplus get Kaiming-uniform
    /// weights (`±sqrt(6 / fan_in)`), the others Xavier-uniform (`±sqrt(6 / (fan_in + fan_out))`).
    pub fn new(config: MlpConfig, seed: u64) -> Result<Self, MlpError> {
        config.validate()?;
        let layers = slots(&config);
        let mut params = vec![0f32; config.num_params()];
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let last = layers.len() - 1;
        for (i, s) in layers.iter().enumerate() {
            let act = if i == last {
                config.output_activation
            } else {
                config.hidden_activation
            };
            let bound = match act {
                Activation::Relu | Activation::Softplus { .. } => (6.0 / s.fan_in as f32).sqrt(),
                _ => (6.0 / (s.fan_in + s.fan_out) as f32).sqrt(),
            };
            for w in &mut params[s.weight..s.bias] {
                *w = rng.gen_range(-bound..=bound);
            }
        }
        Ok(Mlp {
            config,
            layers,
            params,
        })
    }

    /// A network with given parameters (read from a map file).
    pub fn from_params(config: MlpConfig, params: Vec<f32>) -> Result<Self, MlpError> {
        config.validate()?;
        if params.len() != config.num_params() {
            return Err(MlpError::WrongLength {
                what: "MLP parameters",
                expected: config.num_params(),
                got: params.len(),
            });
        }
        if let Some(index) = params.iter().position(|v| !v.is_finite()) {
            return Err(MlpError::NonFiniteParam { index });
        }
        Ok(Mlp {
            layers: slots(&config),
            config,
            params,
        })
    }

    pub fn config(&self) -> &MlpConfig {
        &self.config
    }

    pub fn input_dim(&self) -> usize {
        self.config.dims[0]
    }

    pub fn output_dim(&self) -> usize {
        *self.config.dims.last().unwrap()
    }

    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    pub fn layers(&self) -> &[LayerSlot] {
        &self.layers
    }

    pub fn params(&self) -> &[f32] {
        &self.params
    }

    pub fn params_mut(&mut self) -> &mut [f32] {
        &mut self.params
    }

    pub fn into_params(self) -> Vec<f32> {
        self.params
    }

    /// Layer `i`'s weights, `fan_in x fan_out` row-major.
    pub fn weight(&self, i: usize) -> &[f32] {
        let s = self.layers[i];
        &self.params[s.weight..s.bias]
    }

    pub fn bias(&self, i: usize) -> &[f32] {
        let s = self.layers[i];
        &self.params[s.bias..s.bias + s.fan_out]
    }

    fn activation(&self, layer: usize) -> Activation {
        if layer + 1 == self.layers.len() {
            self.config.output_activation
        } else {
            self.config.hidden_activation
        }
    }

    /// Runs the network on `input` (`n x input_dim`, row-major) and returns the output
    /// (`n x output_dim`, row-major), which lives in `ws` until its next use. The hidden
    /// activations are kept in `ws` for [`Mlp::backward`].
    pub fn forward<'w>(
        &self,
        input: &[f32],
        ws: &'w mut MlpWorkspace,
    ) -> Result<&'w [f32], MlpError> {
        let d_in = self.input_dim();
        if !input.len().is_multiple_of(d_in) {
            return Err(MlpError::WrongLength {
                what: "MLP input (n x input_dim)",
                expected: input.len() / d_in * d_in,
                got: input.len(),
            });
        }
        let n = input.len() / d_in;
        ws.prepare(self, n);
        let acts = RowsMut::all(&mut ws.acts);
        let blocks = n.div_ceil(BLOCK_ROWS);
        (0..blocks).into_par_iter().for_each(|b| {
            let r0 = b * BLOCK_ROWS;
            let rows = BLOCK_ROWS.min(n - r0);
            for (l, s) in self.layers.iter().enumerate() {
                // SAFETY: block `b` touches rows r0..r0+rows of each buffer, disjoint from every
                // other block; the buffers outlive the parallel loop.
                let y = unsafe { acts[l].rows(r0, rows, s.fan_out) };
                let x: &[f32] = if l == 0 {
                    &input[r0 * d_in..(r0 + rows) * d_in]
                } else {
                    unsafe { acts[l - 1].rows(r0, rows, s.fan_in) }
                };
                sgemm(
                    rows,
                    s.fan_out,
                    s.fan_in,
                    y,
                    Strides::row_major(s.fan_out),
                    false,
                    x,
                    Strides::row_major(s.fan_in),
                    &self.params[s.weight..s.bias],
                    Strides::row_major(s.fan_out),
                );
                let bias = &self.params[s.bias..s.bias + s.fan_out];
                let act = self.activation(l);
                for row in y.chunks_exact_mut(s.fan_out) {
                    apply_bias_act(row, bias, act);
                }
            }
        });
        ws.rows = n;
        ws.owner = Some(self.config.dims.clone());
        Ok(ws.output())
    }

    /// Backward of the last [`Mlp::forward`] run with `ws` (same `input`): given `d_output`
    /// (`n x output_dim`), ADDS the parameter gradient into `grad` (length
    /// [`Mlp::num_params`]) and, if asked, WRITES the input gradient into `d_input`
    /// (`n x input_dim`). The forward activations in `ws` are left intact.
    pub fn backward(
        &self,
        input: &[f32],
        d_output: &[f32],
        ws: &mut MlpWorkspace,
        grad: &mut [f32],
        d_input: Option<&mut [f32]>,
    ) -> Result<(), MlpError> {
        let d_in = self.input_dim();
        let d_out = self.output_dim();
        let n = input.len() / d_in;
        if input.len() != n * d_in {
            return Err(MlpError::WrongLength {
                what: "MLP input (n x input_dim)",
                expected: n * d_in,
                got: input.len(),
            });
        }
        if ws.rows != n || ws.owner.as_deref() != Some(&self.config.dims[..]) {
            return Err(MlpError::StaleWorkspace {
                expected: ws.rows,
                got: n,
            });
        }
        check_len("MLP output gradient", d_output.len(), n * d_out)?;
        check_len("MLP parameter gradient", grad.len(), self.num_params())?;
        if let Some(d) = d_input.as_deref() {
            check_len("MLP input gradient", d.len(), n * d_in)?;
        }
        if n == 0 {
            return Ok(());
        }
        let blocks = n.div_ceil(BLOCK_ROWS);
        let groups = blocks.min(MAX_GROUPS);
        let per_group = blocks.div_ceil(groups);
        let groups = blocks.div_ceil(per_group);
        let np = self.num_params();
        // Each layer's weights transposed (`fan_out x fan_in`, row-major, at the layer's
        // offset), so that the input-gradient product has a row-major right operand.
        ws.transposed.resize(np, 0.0);
        for s in &self.layers {
            let w = &self.params[s.weight..s.bias];
            let wt = &mut ws.transposed[s.weight..s.bias];
            for i in 0..s.fan_in {
                for o in 0..s.fan_out {
                    wt[o * s.fan_in + i] = w[i * s.fan_out + o];
                }
            }
        }
        let acts = RowsMut::all(&mut ws.acts);
        let d_input = d_input.map(RowsMut::new);
        let layers = &self.layers;
        let transposed = &ws.transposed[..];
        ws.groups[..groups]
            .par_iter_mut()
            .enumerate()
            .for_each(|(g, scratch)| {
                let GroupScratch {
                    delta_a,
                    delta_b,
                    partial,
                } = scratch;
                partial[..np].fill(0.0);
                let first = g * per_group;
                let last = ((g + 1) * per_group).min(blocks);
                for b in first..last {
                    let r0 = b * BLOCK_ROWS;
                    let rows = BLOCK_ROWS.min(n - r0);
                    let top = layers.len() - 1;
                    // SAFETY: as in forward, blocks own disjoint rows; activations are only read.
                    let y = unsafe { acts[top].rows(r0, rows, d_out) };
                    let dy = &d_output[r0 * d_out..(r0 + rows) * d_out];
                    let act = self.activation(top);
                    let delta = &mut delta_a[..rows * d_out];
                    delta.copy_from_slice(dy);
                    scale_by_derivative(delta, y, act);
                    let (mut cur, mut nxt) = (&mut *delta_a, &mut *delta_b);
                    for l in (0..layers.len()).rev() {
                        let s = layers[l];
                        let delta = &cur[..rows * s.fan_out];
                        let x: &[f32] = if l == 0 {
                            &input[r0 * d_in..(r0 + rows) * d_in]
                        } else {
                            unsafe { acts[l - 1].rows(r0, rows, s.fan_in) }
                        };
                        // dW += x^T delta
                        sgemm(
                            s.fan_in,
                            s.fan_out,
                            rows,
                            &mut partial[s.weight..s.bias],
                            Strides::row_major(s.fan_out),
                            true,
                            x,
                            Strides::transposed(s.fan_in),
                            delta,
                            Strides::row_major(s.fan_out),
                        );
                        let db = &mut partial[s.bias..s.bias + s.fan_out];
                        for row in delta.chunks_exact(s.fan_out) {
                            for (a, &v) in db.iter_mut().zip(row) {
                                *a += v;
                            }
                        }
                        if l == 0 && d_input.is_none() {
                            break;
                        }
                        // delta_prev = delta W^T, times the previous activation's derivative.
                        let wt = &transposed[s.weight..s.bias];
                        let dst: &mut [f32] = if l == 0 {
                            unsafe { d_input.as_ref().unwrap().rows(r0, rows, d_in) }
                        } else {
                            &mut nxt[..rows * s.fan_in]
                        };
                        sgemm(
                            rows,
                            s.fan_in,
                            s.fan_out,
                            dst,
                            Strides::row_major(s.fan_in),
                            false,
                            delta,
                            Strides::row_major(s.fan_out),
                            wt,
                            Strides::row_major(s.fan_in),
                        );
                        if l > 0 {
                            let act = self.activation(l - 1);
                            scale_by_derivative(dst, x, act);
                            std::mem::swap(&mut cur, &mut nxt);
                        }
                    }
                }
            });
        // Reduce the group partials in group order (deterministic), parallel over parameters.
        let partials = &ws.groups[..groups];
        grad.par_chunks_mut(4096)
            .enumerate()
            .for_each(|(c, gchunk)| {
                let (o, len) = (c * 4096, gchunk.len());
                for p in partials {
                    for (a, &v) in gchunk.iter_mut().zip(&p.partial[o..o + len]) {
                        *a += v;
                    }
                }
            });
        Ok(())
    }
}

#[inline(always)]
fn apply_bias_act(row: &mut [f32], bias: &[f32], act: Activation) {
    // One match per row, not per element, so each arm's loop vectorises.
    match act {
        Activation::Identity => row.iter_mut().zip(bias).for_each(|(y, b)| *y += b),
        Activation::Relu => row
            .iter_mut()
            .zip(bias)
            .for_each(|(y, b)| *y = (*y + b).max(0.0)),
        _ => row
            .iter_mut()
            .zip(bias)
            .for_each(|(y, b)| *y = act.apply(*y + b)),
    }
}

/// `d *= f'(x)` given the activation's outputs `y`, element-wise.
#[inline(always)]
fn scale_by_derivative(d: &mut [f32], y: &[f32], act: Activation) {
    // One match per call, not per element, so each arm's loop vectorises.
    match act {
        Activation::Identity => {}
        Activation::Relu => d
            .iter_mut()
            .zip(y)
            .for_each(|(d, &y)| *d = if y > 0.0 { *d } else { 0.0 }),
        _ => d
            .iter_mut()
            .zip(y)
            .for_each(|(d, &y)| *d *= act.derivative_from_output(y)),
    }
}

fn check_len(what: &'static str, got: usize, expected: usize) -> Result<(), MlpError> {
    if got != expected {
        return Err(MlpError::WrongLength {
            what,
            expected,
            got,
        });
    }
    Ok(())
}

/// Per-group scratch of the backward pass.
#[derive(Debug, Default)]
struct GroupScratch {
    delta_a: Vec<f32>,
    delta_b: Vec<f32>,
    partial: Vec<f32>,
}

/// The buffers of an MLP's forward and backward passes. One workspace serves one network at a
/// time (it may be reused for another network; it then regrows). Growing is the only
/// allocation: a steady training loop with a fixed batch size allocates nothing.
#[derive(Debug, Default)]
pub struct MlpWorkspace {
    /// Post-activations of each layer, the last one being the output.
    acts: Vec<Vec<f32>>,
    widths: Vec<usize>,
    groups: Vec<GroupScratch>,
    /// The weights transposed, for the backward pass.
    transposed: Vec<f32>,
    rows: usize,
    owner: Option<Vec<usize>>,
}

impl MlpWorkspace {
    pub fn new() -> Self {
        Self::default()
    }

    /// The output of the last forward pass (`n x output_dim`).
    pub fn output(&self) -> &[f32] {
        match (self.acts.last(), self.widths.last()) {
            (Some(a), Some(&w)) => &a[..self.rows * w],
            _ => &[],
        }
    }

    /// Post-activation of hidden layer `i` (0-based) of the last forward pass (`n x width`).
    pub fn hidden(&self, i: usize) -> &[f32] {
        &self.acts[i][..self.rows * self.widths[i]]
    }

    /// Rows of the last forward pass.
    pub fn rows(&self) -> usize {
        self.rows
    }

    fn prepare(&mut self, mlp: &Mlp, n: usize) {
        let widths: Vec<usize> = mlp.config.dims[1..].to_vec();
        if self.widths != widths {
            self.acts.clear();
            self.widths = widths;
            self.acts.resize_with(self.widths.len(), Vec::new);
        }
        for (a, &w) in self.acts.iter_mut().zip(&self.widths) {
            if a.len() < n * w {
                a.resize(n * w, 0.0);
            }
        }
        let maxw = *mlp.config.dims.iter().max().unwrap();
        let np = mlp.num_params();
        if self.groups.len() < MAX_GROUPS {
            self.groups.resize_with(MAX_GROUPS, GroupScratch::default);
        }
        for g in &mut self.groups {
            if g.delta_a.len() < BLOCK_ROWS * maxw {
                g.delta_a.resize(BLOCK_ROWS * maxw, 0.0);
                g.delta_b.resize(BLOCK_ROWS * maxw, 0.0);
            }
            if g.partial.len() < np {
                g.partial.resize(np, 0.0);
            }
        }
        self.rows = 0;
        self.owner = None;
    }
}

/// A raw view of a buffer that parallel blocks write in disjoint row ranges.
#[derive(Clone, Copy)]
struct RowsMut {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: only used to hand disjoint row ranges to rayon tasks (see `rows`).
unsafe impl Send for RowsMut {}
unsafe impl Sync for RowsMut {}

impl RowsMut {
    fn new(buf: &mut [f32]) -> Self {
        RowsMut {
            ptr: buf.as_mut_ptr(),
            len: buf.len(),
        }
    }

    /// Views of up to [`MAX_LAYERS`] buffers, on the stack (no allocation per call).
    fn all(bufs: &mut [Vec<f32>]) -> [RowsMut; MAX_LAYERS] {
        let mut out = [RowsMut {
            ptr: std::ptr::NonNull::dangling().as_ptr(),
            len: 0,
        }; MAX_LAYERS];
        for (o, b) in out.iter_mut().zip(bufs.iter_mut()) {
            *o = RowsMut::new(b);
        }
        out
    }

    /// Rows `r0..r0+rows` of width `w`.
    ///
    /// # Safety
    /// No two live slices may overlap, and the buffer must outlive the slice.
    #[allow(clippy::mut_from_ref)]
    unsafe fn rows(&self, r0: usize, rows: usize, w: usize) -> &mut [f32] {
        assert!((r0 + rows) * w <= self.len, "row range out of the buffer");
        std::slice::from_raw_parts_mut(self.ptr.add(r0 * w), rows * w)
    }
}

#[cfg(test)]
mod tests;
