"""Numerical constants of the rasterizer, each with its reason (gsplat's values where it has one)."""

ALPHA_THRESHOLD = 1.0 / 255.0
"""A Gaussian-pixel pair with alpha below one 8-bit level is skipped (invisible in an 8-bit image)."""

MAX_ALPHA = 0.99
"""Alpha is clamped below 1 so that 1 - alpha >= 0.01: transmittance stays invertible and the
compositing gradient stays bounded (gsplat, Inria)."""

TRANSMITTANCE_THRESHOLD = 1e-4
"""A ray stops before the Gaussian that would bring its transmittance to <= 1e-4 (= (1-MAX_ALPHA)^2)."""

EPS2D = 0.3
"""Low-pass filter added to the projected 2D covariance (pixels^2): every splat covers >= ~1 px,
which prevents aliasing of small or distant Gaussians (Inria "dilation", gsplat eps2d)."""

FOV_CLAMP_MARGIN = 0.3
"""The EWA Jacobian is evaluated with x/z, y/z clamped to the field of view widened by 30 % of
tan(fov/2), as gsplat: Gaussians far outside the image would otherwise get huge footprints."""

QUAT_NORM_EPS = 1e-24
"""Squared-norm floor when normalising quaternions: a zero quaternion becomes the identity
rotation with a finite (zero) gradient instead of 0/0."""

EXPECTED_DEPTH_EPS = 1e-10
"""Floor on alpha when turning accumulated depth into expected depth (gsplat's ED clamp)."""

MIN_EXTENT_OPACITY = ALPHA_THRESHOLD
"""Gaussians with opacity below this can never reach ALPHA_THRESHOLD and are culled."""

SANE_LIMIT = 1e6
"""A Gaussian with a scale (metres) or colour this large is a diverged one: its squared covariance or its
features would overflow float32 (3.4e38) in projection and compositing. Skipped, like a non-finite one."""

BACKENDS = ("auto", "torch", "cpp", "gsplat")
"""The rasterizer's implementations (``rasterize(..., backend=)``, config ``raster_backend``):
:mod:`visionpad.render.backends` explains each."""
