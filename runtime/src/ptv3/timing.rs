//! Optional per-operation timing of a forward pass with a caller clock
//! (`fn() -> u64`, any unit: nanoseconds on std, cycles on a board).

/// Operation classes of the forward pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Op {
    /// Codes, sorts, coordinate tables, kernel maps.
    Structure,
    /// Embedding: k5 submanifold conv, BN, GELU.
    Embedding,
    /// Block cpe convolutions (k3).
    Conv,
    /// cpe Linear + LayerNorm + residual.
    CpeLinear,
    /// LayerNorm 1, qkv, scores, softmax, weighted sum, projection.
    Attention,
    /// LayerNorm 2, fc1, GELU, fc2.
    Mlp,
    /// Pooling (clusters, Linear, max, BN, GELU).
    Pooling,
    /// Unpooling (both projections, BN, GELU, gather).
    Unpooling,
}

/// Number of [`Op`] classes.
pub const OPS: usize = 8;

/// All classes, in [`OpTimes::t`] order.
pub const ALL_OPS: [Op; OPS] =
    [Op::Structure, Op::Embedding, Op::Conv, Op::CpeLinear, Op::Attention, Op::Mlp, Op::Pooling, Op::Unpooling];

/// Clock ticks spent per operation class.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OpTimes {
    /// Ticks per class, indexed like [`ALL_OPS`].
    pub t: [u64; OPS],
}

impl OpTimes {
    /// Ticks of one class.
    pub fn get(&self, op: Op) -> u64 {
        self.t[op as usize]
    }
    /// Sum over classes.
    pub fn total(&self) -> u64 {
        self.t.iter().sum()
    }
}

/// Accumulates laps when a clock is given; does nothing otherwise.
pub(crate) struct Timer {
    clock: Option<fn() -> u64>,
    last: u64,
    pub times: OpTimes,
}

impl Timer {
    pub fn new(clock: Option<fn() -> u64>) -> Self {
        let last = clock.map_or(0, |c| c());
        Timer { clock, last, times: OpTimes::default() }
    }

    /// Charges the time since the previous lap to `op`.
    #[inline]
    pub fn lap(&mut self, op: Op) {
        if let Some(c) = self.clock {
            let now = c();
            self.times.t[op as usize] += now.saturating_sub(self.last);
            self.last = now;
        }
    }
}
