//! [`Epilogue`]: what a dense kernel (f32 or AMX) does with `x · Wᵀ` before storing it.

/// What happens to `acc = x · Wᵀ` before it is stored into `y`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Epilogue {
    /// Add the layer's bias.
    pub bias: bool,
    /// Add the previous contents of `y` (`y += …`).
    pub accumulate: bool,
    /// Apply ReLU last.
    pub relu: bool,
}

impl Epilogue {
    /// `y = x·Wᵀ + b`.
    pub const LINEAR: Epilogue = Epilogue {
        bias: true,
        accumulate: false,
        relu: false,
    };
    /// `y = relu(x·Wᵀ + b)`.
    pub const RELU: Epilogue = Epilogue {
        bias: true,
        accumulate: false,
        relu: true,
    };
    /// `y += x·Wᵀ + b`.
    pub const ACCUMULATE: Epilogue = Epilogue {
        bias: true,
        accumulate: true,
        relu: false,
    };
    /// `y = relu(y + x·Wᵀ + b)`.
    pub const ACCUMULATE_RELU: Epilogue = Epilogue {
        bias: true,
        accumulate: true,
        relu: true,
    };
}
