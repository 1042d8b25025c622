# Bank of exactly discretised models over a grid of candidate delays (multiples of dt in
# [h_min, h_max]) sharing one least-squares estimate of the plant's own parameters (A+ΔA,
# B+ΔB and a constant disturbance as the exact discretisation sees them); ĥ is the candidate
# with the smallest windowed prediction error (with hysteresis), refined between grid points by
# a parabola. A standard construction (separable least squares), see fpjax.estimator.
# controller.h = initial ĥ.
name: bank
candidates: 101    # models in the bank (structural: a new value compiles anew), >= 3
lam: 0.9999        # least-squares forgetting factor per step, (0, 1]
mu: 0.99           # prediction-error window forgetting factor per step, (0, 1]
hyst: 0.8          # a candidate must beat the chosen one by this share of its windowed error
floor: 1.0e-8      # error floor, a share of the window's mean |x_k - x_{k-1}|²
ridge: 1.0e-10     # regularisation toward the previous estimate (share of diag R)
info_min: 1.0e-6   # excitation threshold on the normalised information (ĥ and Θ hold below it)
fit_tol: 0.9       # the parameters are fitted while the chosen model is within this share of the best
h_min: 0.0         # first candidate [s]
h_max: ${h_max}    # last candidate [s] (grid: multiples of dt spanning [h_min, h_max])
