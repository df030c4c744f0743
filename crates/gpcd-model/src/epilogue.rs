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
    const fn new(bias: bool, accumulate: bool, relu: bool) -> Epilogue {
        Epilogue {
            bias,
            accumulate,
            relu,
        }
    }

    /// `y = x·Wᵀ + b`.
    pub const LINEAR: Epilogue = Epilogue::new(true, false, false);
    /// `y = relu(x·Wᵀ + b)`.
    pub const RELU: Epilogue = Epilogue::new(true, false, true);
    /// `y += x·Wᵀ + b`.
    pub const ACCUMULATE: Epilogue = Epilogue::new(true, true, false);
    /// `y = relu(y + x·Wᵀ + b)`.
    pub const ACCUMULATE_RELU: Epilogue = Epilogue::new(true, true, true);
}
