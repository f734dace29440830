"""Image models of PI-RIG for 84x84 RGB frames: the beta-VAE (RIG, Skew-Fit), the context-conditioned
VAE (CC-RIG) and the physics-informed p3-VAE (PI-RIG).

Paper: Nguyen et al., "Physically-Grounded Goal Imagination: Physics-Informed VAE for
Self-Supervised RL", Sections 3.2-4.3.
  Eq. (3)  L_VAE = -E_q[log p(x|z)] + beta KL(q(z|x) || p(z))      -> beta_vae_loss
  Eq. (4)  L_RIG = E||x - D(E(x))||^2 + beta KL                      -> beta_vae_loss (Gaussian, fixed sigma)
  Eq. (5)  E[x] = f_E(F[f_I^theta(z_I), z_E])                        -> P3Decoder.forward
  Eq. (6)  mu_I, sigma_I = f_I(E(x))                                 -> P3VAE.encode_I
  Eq. (7)  mu_E, sigma_E = f_E(E(x), mu_I)                           -> P3VAE.encode_E
  Eq. (8)  L(x, z_I*)  supervised ELBO                               -> supervised_elbo
  Eq. (9)  U(x)        unsupervised ELBO with stop-gradient          -> unsupervised_elbo
  Eq. (10) L_Enhanced = alpha L + (1-alpha) U + lambda L_c           -> p3vae_objective
  Alg. 1 l.7 physics loss P_tau(z_I)                                 -> physics_loss
  (Skew-Fit) importance-sampled log p^(x)                            -> skew_log_p

Interpretation: z_I is the physical state a frame shows, normalised; f_I^theta a trainable affine map
then de-normalisation; F the task ODE's RK4 rollout (k = 0 reconstructs x_t, k = 1 predicts x_{t+1} from
a_t); f_E a fixed physics layer (forward kinematics, the env's camera matrix, Gaussian key-point maps) and
a trainable renderer conditioned on z_E (a deviation from the paper: a fixed layer alone cannot paint).

References (ideas and numbers only, no code copied): Kingma & Welling 2014, VAE (reparameterisation,
  closed-form KL); Higgins et al. 2017, beta-VAE; Nair et al. 2018, RIG, whose rlkit pusher example
  (examples/rig/pusher/rig.py) trains its ConvVAE with representation_size=4, beta=10/128; Pong et al.
  2020, Skew-Fit (p^(x) by importance sampling, weights p^(x)^alpha, alpha=-1); Nair et al. 2020, CC-RIG
  (the context-conditioned VAE); Thoreau et al. 2022, p3VAE (semi-supervised L/U/L_c, stop-gradient of U
  on the decoder); Jakab et al. 2018 (key-point heat maps as a rendering bottleneck); Finn et al. 2016,
  Deep Spatial Autoencoders (spatial soft-argmax); Shi et al. 2016, sub-pixel convolution (pixel_shuffle).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F_nn
from torch.func import functional_call

import physics as physics_module

IMAGE_SIZE = 84
LOG_2PI = math.log(2.0 * math.pi)

# Decoder noise of p(x|z) = N(x; x_hat, SIGMA_X^2 I), x in [0, 1]: a puck moved by one pixel (~30 pixel values changing
# by ~0.5) costs ~400 nats, far above the few nats the KL charges per latent: small objects stay in the code.
SIGMA_X = 0.1
KEYPOINT_TEMP = 20.0  # Soft-argmax temperature of a scaled ConvEncoder (every VAE's), see ConvEncoder
# beta of Eqs. (3)-(4), beta-VAE and CC-VAE: a pixel's squared error weighs 1/(2 sigma_x^2 beta) = 5 per KL
# nat; rlkit's RIG pusher (10/128, Bernoulli over 48x48x3) about 8 per object pixel.
BETA = 10.0


def as_image_tensor(x) -> torch.Tensor:
    """Accept (B,84,84,3) uint8 numpy/torch or (B,3,84,84) float; return (B,3,84,84) float32 in [0,1]."""
    x = torch.from_numpy(np.ascontiguousarray(x)) if isinstance(x, np.ndarray) else x
    x = x.unsqueeze(0) if x.dim() == 3 else x
    if x.dtype == torch.uint8:  # (B, 84, 84, 3) uint8 -> (B, 3, 84, 84) float32 in [0, 1]
        return x.permute(0, 3, 1, 2).float().div_(255.0)
    x = x.float()
    return x.permute(0, 3, 1, 2) if x.shape[-1] == 3 and x.shape[1] != 3 else x  # float (B, 84, 84, 3) too


# --- Conv encoder / decoder for 84x84 RGB ----------------------------------------------------
def _convs(widths, strides):
    """3x3 convs (padding 1), widths[i] -> widths[i + 1] channels at stride strides[i], ReLU between."""
    layers = [m for c_in, c_out, stride in zip(widths[:-1], widths[1:], strides)
              for m in (nn.Conv2d(c_in, c_out, 3, stride, 1), nn.ReLU())]
    return nn.Sequential(*layers[:-1])


class ConvEncoder(nn.Module):
    """E(x) -> [2C key-point coordinates, feature_dim features]: stride-2 convs 16-32 (84 -> 42 -> 21), a
    conv giving C maps at 21x21, their spatial soft-argmax (Finn et al. 2016) and a global path. Why the
    soft-argmax: a flatten + linear head memorises the training frames' positions; it reads them off maps."""

    def __init__(self, in_channels: int = 3, feature_dim: int = 256, keypoints: int = 32, scaled: bool = False):
        super().__init__()
        # scaled (every VAE here): input x 1/std of the mean-subtracted frames, maps x KEYPOINT_TEMP; else the maps
        # are flat (mu varies ~1e-4 over frames): any beta, even 0, collapses to the mean frame, and the p3-VAE's
        # f_I barely reads the reacher's elbow (L_c ~1 against ~0.05 scaled, 5k frames, 6 epochs).
        self.scaled, self.temperature = scaled, (KEYPOINT_TEMP if scaled else 1.0)
        self.register_buffer("input_gain", torch.tensor(1.0))
        C, n = keypoints, 21
        self.conv = _convs([in_channels, 16, 32, C], strides=[2, 2, 1])  # 84 -> 42 -> 21 -> C maps at 21
        self.glob = nn.Sequential(nn.ReLU(), *_convs([C, 32, 64], strides=[2, 2]), nn.ReLU())  # -> 64 x 6x6
        self.fc = nn.Linear(64 * 6 * 6, feature_dim)
        self.register_buffer("coords", (torch.arange(n, dtype=torch.float32) + 0.5) / n * 2 - 1)
        # The data's mean frame, subtracted at the input (set by fit_mean_image before training)
        self.register_buffer("mean_image", torch.full((in_channels, IMAGE_SIZE, IMAGE_SIZE), 0.5))
        self.register_buffer("mean_fitted", torch.tensor(False))
        self.coord_dim = 2 * keypoints  # the first coord_dim features are the soft-argmax (u, v)
        self.feature_dim = self.coord_dim + feature_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv((x - self.mean_image) * self.input_gain)  # what differs from the mean frame; (B, C, n, n)
        points = spatial_soft_argmax(h * self.temperature, self.coords)  # (B, 2C)
        g = self.glob(h).flatten(1)  # (B, 64, 6, 6) -> (B, 2304)
        # ELU, not ReLU: with ReLU the whole fc layer dies early on these near-constant frames
        return torch.cat([points, F_nn.elu(self.fc(g))], 1)  # (B, coord_dim + feature_dim)


def spatial_soft_argmax(h, coords):
    """Each (n, n) map of h (B, C, n, n) as a distribution p = softmax over its cells -> its expected
    column u and row v in the units of coords (n cell centres), [u, v] (B, 2C) (Finn et al. 2016)."""
    p = F_nn.softmax(h.flatten(2), -1).view(h.shape)  # (B, C, n*n) -> (B, C, n, n)
    p_u, p_v = p.sum(2), p.sum(3)  # (B, C, n) marginals over columns and over rows
    return torch.cat([(p_u * coords).sum(-1), (p_v * coords).sum(-1)], 1)  # [u, v], (B, 2C)


class ConvDecoder(nn.Module):
    """Mirror of ConvEncoder with transposed convs: z -> (B, 64, 6, 6) -> ... -> (B, 3, 84, 84)."""

    def __init__(self, in_dim: int, out_channels: int = 3, zero_init: bool = False):
        super().__init__()
        self.fc = nn.Linear(in_dim, 64 * 6 * 6)
        self.register_buffer("mean_image", torch.full((out_channels, IMAGE_SIZE, IMAGE_SIZE), 0.5))
        self.register_buffer("mean_fitted", torch.tensor(False))
        self.deconv = nn.Sequential(
            nn.ReLU(), nn.ConvTranspose2d(64, 32, 3, 2, 1), nn.ReLU(),  # (B, 32, 11, 11)
            nn.ConvTranspose2d(32, 32, 3, 2, 1), nn.ReLU(),  # (B, 32, 21, 21)
            nn.ConvTranspose2d(32, 16, 4, 2, 1), nn.ReLU(),  # (B, 16, 42, 42)
            nn.ConvTranspose2d(16, out_channels, 4, 2, 1))  # (B, 3, 84, 84)
        if zero_init:  # start at the mean frame: a random z -> image map costs ~200 nats the net first undoes
            nn.init.zeros_(self.deconv[-1].weight), nn.init.zeros_(self.deconv[-1].bias)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Unbounded mean of p(x|z) (no sigmoid: a saturated one has ~zero gradient on the white table)."""
        h = self.fc(z).view(-1, 64, 6, 6)  # (B, in_dim) -> (B, 64, 6, 6)
        return self.deconv(h) + self.mean_image  # (B, 3, 84, 84): the net paints the difference


class GaussianHead(nn.Module):
    """Linear map features -> (mu, logvar) of a diagonal Gaussian; logvar clamped for stability."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.mu, self.logvar = nn.Linear(in_dim, out_dim), nn.Linear(in_dim, out_dim)

    def forward(self, h):
        return self.mu(h), self.logvar(h).clamp(-12.0, 6.0)


@torch.no_grad()
def fit_mean_image(model, images, max_frames: int = 2000):
    """Set once the mean frame of every ConvEncoder/ConvDecoder of `model` (a model retrained online keeps
    it). Why: objects cover < 1% of a frame, so at init all frames get nearly one code and a beta-VAE (even
    at beta = 0) sits on the empty table for minutes; relative to the mean frame they are all the signal."""
    x = as_image_tensor(images[np.linspace(0, len(images) - 1, min(len(images), max_frames)).astype(int)])
    mean = x.mean(0)  # (N, 3, 84, 84) -> (3, 84, 84)
    for m in model.modules():
        if isinstance(m, (ConvEncoder, ConvDecoder)) and not bool(m.mean_fitted):
            m.mean_image.copy_(mean.repeat(m.mean_image.shape[0] // 3, 1, 1))  # (3 or 6, 84, 84)
            m.mean_fitted.fill_(True)
            if getattr(m, "scaled", False):
                m.input_gain.fill_(1.0 / float((x - mean).std().clamp_min(1e-3)))


def reparameterize(mu, logvar, generator=None):
    """z = mu + sigma * eps, eps ~ N(0, I) (Kingma & Welling 2014)."""
    return mu + torch.exp(0.5 * logvar) * torch.randn(mu.shape, generator=generator, dtype=mu.dtype)


# --- Loss terms shared by every VAE ----------------------------------------------------------
def reconstruction_log_lik(x, x_hat, sigma: float = SIGMA_X):
    """log p(x|z) of Eqs. (3), (8), (9), N(x; x_hat, sigma^2 I) summed over pixels -> (B,): Eq. (4)'s
    squared error over 2 sigma^2, plus a constant kept so that skew_log_p returns a real log density."""
    D = x[0].numel()
    sq = (x - x_hat).pow(2).flatten(1).sum(1)  # (B, 3*84*84) -> (B,)
    return -0.5 * sq / sigma ** 2 - D * (math.log(sigma) + 0.5 * LOG_2PI)


def gaussian_kl(mu, logvar, mu_p=None, logvar_p=None):
    """Closed-form KL(N(mu, e^logvar) || N(mu_p, e^logvar_p)) summed over the last dim -> (B,): the
    KL term of Eqs. (3), (4), (8), (9); the prior defaults to p(z) = N(0, I)."""
    mu_p = torch.zeros_like(mu) if mu_p is None else mu_p
    logvar_p = torch.zeros_like(logvar) if logvar_p is None else logvar_p
    return 0.5 * (logvar_p - logvar + (logvar.exp() + (mu - mu_p).pow(2)) / logvar_p.exp() - 1.0).sum(-1)


def std_normal_log_prob(z):
    """log N(z; 0, I) summed over the last dim -> (B,): the log p(z) of Eqs. (8)-(9)."""
    return -0.5 * (z.pow(2) + LOG_2PI).sum(-1)


def diag_normal_log_prob(z, mu, logvar):
    """log N(z; mu, e^logvar) summed over the last dim -> (B,): the log q(z|x) of Eq. (9)."""
    return -0.5 * ((z - mu).pow(2) / logvar.exp() + logvar + LOG_2PI).sum(-1)


def beta_vae_loss(log_lik, kl, beta: float = BETA):
    """Negative beta-ELBO, Eq. (3) (= Eq. (4) for a fixed-variance Gaussian): mean of -log p + beta KL."""
    return (-log_lik + beta * kl).mean()


class ImageVAE(nn.Module):
    """Every model's encode(x) = mean of q(z|x), decode(z) = mean of p(x|z) in [0, 1], prior z ~ N(0, I)."""
    kl_scale = 1.0  # KL warm-up factor of the beta-VAE / CC-VAE losses, set by train_vae

    def encode(self, x, *context):
        return self.encode_dist(x, *context)[0]

    def decode_mean(self, z):
        return self.decoder(z)  # unbounded mean of p(x|z), used by the likelihood

    def decode(self, z, *args, **kwargs):
        return self.decode_mean(z, *args, **kwargs).clamp(0.0, 1.0)  # (B, 3, 84, 84) in [0, 1]

    def sample_prior(self, n: int, generator=None):
        return torch.randn(n, self.latent_dim, generator=generator)


class BetaVAE(ImageVAE):
    """beta-VAE, Eqs. (3)-(4): q(z|x) = N(mu(x), sigma(x)^2), p(z) = N(0, I), Gaussian p(x|z)."""

    def __init__(self, latent_dim: int = 4, beta: float = BETA, sigma_x: float = SIGMA_X, labels=None,
                 lam: float = 1e4):
        super().__init__()
        self.latent_dim, self.beta, self.sigma_x = latent_dim, beta, sigma_x
        self.encoder = ConvEncoder(3, scaled=True)
        self.head = GaussianHead(self.encoder.feature_dim, latent_dim)
        self.decoder = ConvDecoder(latent_dim, zero_init=True)
        # The "labels without physics" ablation: the first |z_I| dims regressed onto the labelled
        # frames' normalised states (L_c of Eq. 10, weight lam as the p3-VAE's), half of each batch labelled
        self.labels = labels is not None
        if self.labels:
            mean, std, self.z_index = labels
            self.label_state = AffineState(mean, std)
            self.lam, self.labelled_share = lam, 0.5

    def encode_dist(self, x):
        return self.head(self.encoder(as_image_tensor(x)))

    def loss(self, batch):
        x = as_image_tensor(batch["image"])
        mu, logvar = self.encode_dist(x)
        z = reparameterize(mu, logvar)
        log_lik, kl = reconstruction_log_lik(x, self.decode_mean(z), self.sigma_x), gaussian_kl(mu, logvar)
        loss = beta_vae_loss(log_lik, kl, self.beta * self.kl_scale)
        info = {"log_lik": log_lik.mean().item(), "kl": kl.mean().item()}
        lab = torch.as_tensor(batch["labelled"]).bool() if self.labels else torch.zeros(1, dtype=torch.bool)
        if lab.any():
            z_star = self.label_state.normalise(torch.as_tensor(batch["state"], dtype=torch.float32)[lab][:, self.z_index])
            L_c = label_regression_loss(mu[lab, :len(self.z_index)], z_star).mean()
            loss, info["L_c"] = loss + self.lam * L_c, L_c.item()
        return loss, {"loss": loss.item(), **info}


def conditional_elbo_loss(log_lik_x, kl_z, log_lik_x0, kl_c, beta: float = BETA):
    """CC-VAE loss (Nair et al. 2020): the CVAE ELBO of x given the context c(x0), plus a VAE term
    reconstructing x0 from c alone so that the context code keeps the information of x0:
    -[log p(x|z,c) - beta KL(q(z|x,x0)||p(z))] - [log p(x0|c) - beta KL(q(c|x0)||p(c))], Eq. (3) twice."""
    return (-log_lik_x + beta * kl_z - log_lik_x0 + beta * kl_c).mean()


class ConditionalVAE(ImageVAE):
    """CC-VAE: encoder q(z|x, x0) sees x and x0 stacked as 6 channels; context encoder q(c|x0);
    decoder p(x|z, c); context decoder p(x0|c). Latent for RL = [z, c(x0)] with c(x0) = mean of q(c|x0)."""

    def __init__(self, z_dim: int = 4, context_dim: int = 4, beta: float = BETA, sigma_x: float = SIGMA_X):
        super().__init__()
        self.z_dim, self.context_dim, self.latent_dim = z_dim, context_dim, z_dim + context_dim
        self.beta, self.sigma_x = beta, sigma_x
        self.encoder = ConvEncoder(6, scaled=True)
        self.head = GaussianHead(self.encoder.feature_dim, z_dim)
        self.context_encoder = ConvEncoder(3, scaled=True)
        self.context_head = GaussianHead(self.context_encoder.feature_dim, context_dim)
        self.decoder = ConvDecoder(self.latent_dim, zero_init=True)
        self.context_decoder = ConvDecoder(context_dim, zero_init=True)

    def context_dist(self, x0):
        return self.context_head(self.context_encoder(as_image_tensor(x0)))

    def posteriors(self, x, x0):
        """(mu_z, logvar_z) of q(z|x, x0), x and x0 stacked as 6 channels, and (mu_c, logvar_c) of q(c|x0)."""
        return (*self.head(self.encoder(torch.cat([x, x0], 1))), *self.context_dist(x0))

    def encode_z(self, x, x0):
        """mu_z of q(z|x, x0) alone (for a caller that knows c(x0) already); x0: one context frame or one per frame."""
        x = as_image_tensor(x)
        return self.head(self.encoder(torch.cat([x, as_image_tensor(x0).expand_as(x)], 1)))[0]

    def encode_dist(self, x, x0=None):
        """(mu, logvar) of the full latent [z, c]; without x0 a frame is its own context."""
        x = as_image_tensor(x)
        mu_z, logvar_z, mu_c, logvar_c = self.posteriors(x, x if x0 is None else as_image_tensor(x0))
        return torch.cat([mu_z, mu_c], 1), torch.cat([logvar_z, logvar_c], 1)  # (B, latent_dim)

    def sample_prior(self, x0, generator=None):
        """One latent [z ~ N(0, I), c(x0)] per context frame x0."""
        mu_c = self.context_dist(x0)[0]  # (B, context_dim)
        return torch.cat([torch.randn(mu_c.shape[0], self.z_dim, generator=generator), mu_c], 1)  # (B, latent_dim)

    def loss(self, batch):
        x, x0 = as_image_tensor(batch["image"]), as_image_tensor(batch["x0"])
        mu_z, logvar_z, mu_c, logvar_c = self.posteriors(x, x0)
        z, c = reparameterize(mu_z, logvar_z), reparameterize(mu_c, logvar_c)
        log_lik_x = reconstruction_log_lik(x, self.decoder(torch.cat([z, c], 1)), self.sigma_x)
        log_lik_x0 = reconstruction_log_lik(x0, self.context_decoder(c), self.sigma_x)
        kl_z, kl_c = gaussian_kl(mu_z, logvar_z), gaussian_kl(mu_c, logvar_c)
        loss = conditional_elbo_loss(log_lik_x, kl_z, log_lik_x0, kl_c, self.beta * self.kl_scale)
        terms = {"log_lik": log_lik_x, "log_lik_x0": log_lik_x0, "kl_z": kl_z, "kl_c": kl_c}
        return loss, {"loss": loss.item(), **{k: v.mean().item() for k, v in terms.items()}}


@torch.no_grad()
def skew_log_p(model, x, K: int = 10, generator=None, sigma: float = 1.0):
    """Importance-sampled log p^(x) (Skew-Fit, Pong et al. 2020) -> (B,), for every model here (a
    ConditionalVAE's frame is its own context): log p^(x) = logmeanexp_k [log p(x|z_k) + log p(z_k) -
    log q(z_k|x)], z_k ~ q(z|x), k = 1..K. p(x|z) = N(x; x_hat(z), sigma^2 I) with sigma = 1, as rlkit's
    Skew-Fit scores frames ("gaussian_identity_variance") whatever the training likelihood: with the
    training sigma_x = 0.1, log p^ of pusher frames spreads ~1000 nats and p^(x)^alpha sits on one frame."""
    x = as_image_tensor(x)
    mu, logvar = model.encode_dist(x)
    terms = []
    for _ in range(K):
        z = reparameterize(mu, logvar, generator)
        log_px = reconstruction_log_lik(x, model.decode_mean(z), sigma)
        terms.append(log_px + std_normal_log_prob(z) - diag_normal_log_prob(z, mu, logvar))
    return torch.logsumexp(torch.stack(terms, 0), 0) - math.log(K)  # (K, B) -> (B,)


# --- p3-VAE (PI-RIG): decoder f_I^theta -> RK4 rollout F -> fixed physics layer -> renderer(z_E)
class AffineState(nn.Module):
    """f_I^theta: z_I (normalised) -> y = state_mean + state_std * (A z_I + b), A = I, b = 0 at init."""

    def __init__(self, state_mean, state_std):
        super().__init__()
        self.linear = nn.Linear(len(state_mean), len(state_mean))
        nn.init.eye_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)
        self.register_buffer("state_mean", torch.as_tensor(np.asarray(state_mean), dtype=torch.float32))
        self.register_buffer("state_std", torch.as_tensor(np.asarray(state_std), dtype=torch.float32))

    def forward(self, z_I):
        return self.state_mean + self.state_std * self.linear(z_I)  # (B, dim_I) physical units

    def normalise(self, state):
        """The label z_I* of a simulator state: the inverse of the de-normalisation only."""
        return (state - self.state_mean) / self.state_std


# Kinematic chains drawn as line maps by the physics layer (pairs of physics.keypoint_names): the
# reacher's two links are ~20 px long, too long for the renderer's receptive field to join two dots.
SKELETON = {"reacher": (("base", "elbow"), ("elbow", "tip")), "pusher": (), "pickplace": (("pad_l", "pad_r"),)}


class PhysicsLayer(nn.Module):
    """The non-trainable f_E of Eq. (5): forward kinematics -> camera projection pixel = (u/w, v/w), [u, v, w]^T =
    P [x, y, z, 1]^T (u the column, v the row, pixel (r, c) centred at (c + 0.5, r + 0.5)) -> a Gaussian map
    exp(-d^2 / (2 sigma_px^2)) per key point, then one per SKELETON link (d = distance to the projected segment)."""

    def __init__(self, physics, camera_matrix, sigma_px: float = 1.5, size: int = IMAGE_SIZE):
        super().__init__()
        object.__setattr__(self, "physics", physics)  # not a submodule: nothing of it can be trained
        self.sigma_px, self.size = sigma_px, size
        self.register_buffer("P", torch.as_tensor(np.asarray(camera_matrix), dtype=torch.float32))
        self.register_buffer("grid", torch.arange(size, dtype=torch.float32) + 0.5)  # pixel centres
        self.keypoint_names = names = list(physics.keypoint_names)
        self.links = [(names.index(a), names.index(b)) for a, b in SKELETON.get(physics.name, ())]
        self.num_maps = len(names) + len(self.links)

    def project(self, points):
        """(B, K, 3) world -> (B, K, 2) pixel (column u, row v)."""
        uvw = torch.cat([points, torch.ones_like(points[..., :1])], -1) @ self.P.T  # (B, K, 4) -> (B, K, 3)
        return uvw[..., :2] / uvw[..., 2:].clamp_min(1e-6)  # (B, K, 2); a point behind the camera would flip: clamp

    def keypoint_maps(self, pixels):
        """(B, K, 2) pixels -> (B, K, H, W) Gaussian heat maps."""
        gu = (self.grid.view(1, 1, 1, -1) - pixels[..., 0, None, None]).pow(2)  # (B, K, 1, W)
        gv = (self.grid.view(1, 1, -1, 1) - pixels[..., 1, None, None]).pow(2)  # (B, K, H, 1)
        return torch.exp(-(gu + gv) / (2.0 * self.sigma_px ** 2))  # (B, K, H, W)

    def link_maps(self, pixels):
        """(B, K, 2) pixels -> (B, L, H, W): Gaussian of the distance to each projected link."""
        a = pixels[:, [i for i, _ in self.links]][..., None, None, :]  # (B, L, 1, 1, 2)
        b = pixels[:, [j for _, j in self.links]][..., None, None, :]
        g = torch.stack(torch.meshgrid(self.grid, self.grid, indexing="xy"), -1)  # (H, W, 2): column, row
        ab = b - a
        t = (((g - a) * ab).sum(-1) / ab.pow(2).sum(-1).clamp_min(1e-6)).clamp(0, 1)  # (B, L, H, W)
        return torch.exp(-(g - a - t[..., None] * ab).pow(2).sum(-1) / (2.0 * self.sigma_px ** 2))  # d^2 to the link

    def forward(self, y_ode):
        pixels = self.project(self.physics.forward_kinematics(y_ode))  # (B, K, 3) world -> (B, K, 2)
        maps = self.keypoint_maps(pixels)
        return torch.cat([maps, self.link_maps(pixels)], 1) if self.links else maps  # (B, K + L, H, W)


class Renderer(nn.Module):
    """Trainable painter: [key-point maps (K), z_E broadcast (dim_E)] -> RGB (B, 3, 84, 84), sub-pixel
    (Shi et al. 2016) so that a CPU can afford it (~13 M multiply-adds a frame): pixel_unshuffle folds the
    maps into 4K channels at 42x42, a small U-Net works at 42 and 21 (receptive field ~ +-16 px at 84,
    enough to paint each part at its size around its key point), pixel_shuffle unfolds 12 channels to RGB."""

    def __init__(self, num_maps: int, dim_E: int, width: int = 16):
        super().__init__()
        self.down1 = nn.Conv2d(4 * num_maps + dim_E, width, 3, 1, 1)  # (B, 16, 42, 42)
        self.down2 = nn.Conv2d(width, 32, 3, 2, 1)                    # (B, 32, 21, 21)
        self.mid = nn.Conv2d(32, 32, 3, 1, 2, dilation=2)             # (B, 32, 21, 21)
        self.up = nn.ConvTranspose2d(32, width, 4, 2, 1)              # (B, 16, 42, 42)
        self.out = nn.Conv2d(2 * width, 12, 1)                        # (B, 12, 42, 42)
        # The static scene (table, walls, arm base), folded alike: a translation-equivariant conv net
        # cannot know where the table edges are, a learned background can; objects are residuals on it.
        self.background = nn.Parameter(torch.zeros(1, 12, 42, 42))
        # z_E enters with zero weights, used only for what the key points do not explain (nothing, in
        # these fixed-appearance scenes). q(z_E|x) still leaves the prior (on the pusher, mu_E ~ 5 in
        # every frame), so Eq. (11)'s goals keep the current frame's z_E (pirig.pirig_goal).
        with torch.no_grad():
            self.down1.weight[:, 4 * num_maps:].zero_()

    def forward(self, maps, z_E):
        h0 = F_nn.pixel_unshuffle(maps, 2)  # (B, M, 84, 84) -> (B, 4M, 42, 42), M maps
        h0 = torch.cat([h0, z_E[:, :, None, None].expand(-1, -1, *h0.shape[2:])], 1)  # (B, 4M + dim_E, 42, 42)
        h1 = F_nn.relu(self.down1(h0))
        h2 = F_nn.relu(self.down2(h1))
        h2 = F_nn.relu(self.mid(h2)) + h2
        u = F_nn.relu(self.up(h2))
        rgb = self.out(torch.cat([u, h1], 1)) + self.background  # (B, 32, 42, 42) -> (B, 12, 42, 42)
        return F_nn.pixel_shuffle(rgb, 2) + 0.5  # (B, 12, 42, 42) -> (B, 3, 84, 84), unbounded mean


class P3Decoder(nn.Module):
    """Eq. (5): E[x] = f_E(F[f_I^theta(z_I), z_E]), F = physics.rollout: k RK4 steps from to_ode(y), action held."""

    def __init__(self, physics, camera_matrix, state_mean, state_std, dim_E, sigma_px):
        super().__init__()
        object.__setattr__(self, "physics", physics)
        self.f_I_theta = AffineState(state_mean, state_std)
        self.physics_layer = PhysicsLayer(physics, camera_matrix, sigma_px)
        self.renderer = Renderer(self.physics_layer.num_maps, dim_E)

    def forward(self, z_I, z_E, action=None, k: int = 0, with_next: bool = False):
        """Image after k control steps; with_next: (x_hat_t, x_hat_t+1) from one batched renderer call."""
        y = self.f_I_theta(z_I)
        if not with_next:
            return self.renderer(self.physics_layer(self.physics.rollout(y, action, k)), z_E)
        y_ode = self.physics.rollout(y, action, 0)
        y_both = torch.cat([y_ode, self.physics.step(y_ode, action)], 0)  # (2B, ode_dim): k = 0 and k = 1
        return self.renderer(self.physics_layer(y_both), torch.cat([z_E, z_E], 0)).chunk(2, 0)  # (2B, 3, 84, 84) halves


class P3VAE(ImageVAE):
    """Enhanced p3-VAE, Eqs. (5)-(10) and Algorithm 1: z = [z_I, z_E], z_I (dim_I = len(physics.z_index))
    the frame's physical state in normalised units, z_E (dim_E) the appearance rest. Weights alpha, lam,
    w_*: see p3vae_objective; train_vae draws labelled_share of each batch from the labelled frames."""

    def __init__(self, env_name, camera_matrix, state_mean, state_std, dim_E: int = 4,
                 sigma_px: float = 1.5, sigma_x: float = SIGMA_X, alpha: float = 0.5, lam: float = 1e4,
                 w_constraint: float = 10.0, w_ode: float = 10.0, w_energy: float = 10.0, w_next: float = 1.0,
                 labelled_share: float = 0.5, stop_gradient: bool = True):
        super().__init__()
        physics = physics_module.PHYSICS[env_name]
        object.__setattr__(self, "physics", physics)  # shared task model, not a trainable submodule
        self.env_name, self.dim_I, self.dim_E = env_name, len(physics.z_index), dim_E
        self.latent_dim = self.dim_I + dim_E
        self.sigma_x, self.alpha, self.lam, self.labelled_share = sigma_x, alpha, lam, labelled_share
        self.w_constraint, self.w_ode, self.w_energy, self.w_next = w_constraint, w_ode, w_energy, w_next
        self.stop_gradient = stop_gradient  # False: the ablation in which U also trains the decoder
        self.encoder = ConvEncoder(3, scaled=True)
        # f_I reads only E's soft-argmax key points (with the global features it memorises the labelled
        # frames), by an MLP: joint angles are non-linear (atan2) in them. f_E reads all of E(x) and mu_I.
        self.f_I_body = nn.Sequential(nn.Linear(self.encoder.coord_dim, 128), nn.ELU())
        self.f_I = GaussianHead(128, self.dim_I)
        # Start q(z_I|x) narrow (sigma 0.05 std): a part drawn more than its size away costs the same at any
        # distance, so from a wide start (KL pulls sigma to 1, the renderer still blank) nothing narrows it.
        with torch.no_grad():
            self.f_I.logvar.weight.mul_(0.1)
            self.f_I.logvar.bias.fill_(2.0 * math.log(0.05))
        self.f_E = nn.Sequential(nn.Linear(self.encoder.feature_dim + self.dim_I, 128), nn.ReLU())
        self.f_E_head = GaussianHead(128, dim_E)
        self.decoder = P3Decoder(physics, camera_matrix, state_mean, state_std, dim_E, sigma_px)

    def encode_I(self, h):
        return self.f_I(self.f_I_body(h[:, :self.encoder.coord_dim]))  # Eq. (6): mu_I, logvar_I

    def encode_E(self, h, z_I_cond):
        """Eq. (7): f_E(E(x), mu_I); the supervised ELBO conditions on the label z_I* instead."""
        return self.f_E_head(self.f_E(torch.cat([h, z_I_cond], 1)))  # (B, feat + dim_I) -> (B, dim_E)

    def encode_dist(self, x):
        h = self.encoder(as_image_tensor(x))
        mu_I, logvar_I = self.encode_I(h)
        mu_E, logvar_E = self.encode_E(h, mu_I)
        return torch.cat([mu_I, mu_E], 1), torch.cat([logvar_I, logvar_E], 1)  # (B, dim_I + dim_E)

    def physical_state(self, z):
        return self.decoder.f_I_theta(z[:, :self.dim_I])  # f_I^theta(z_I)

    def normalise(self, state):
        return self.decoder.f_I_theta.normalise(torch.as_tensor(state, dtype=torch.float32))

    def decode_mean(self, z, action=None, k: int = 0):
        """k = 0: the frame of z; k = 1: the next frame after action a (F = one RK4 control step)."""
        return self.decoder(z[:, :self.dim_I], z[:, self.dim_I:], action, k)

    def loss(self, batch):
        return p3vae_objective(self, batch)


def _decode_terms(decode_fn, model, x, z_I, z_E, x_next, action):
    """For L and U: log p(x_t|z) and log p(x_{t+1} | F_1[f_I^theta(z_I), a_t], z_E) (Eq. 5 with k = 1), from
    one batched decoder call. One latent explains the pair given a_t, so their sum is still an ELBO's
    likelihood: a physics-consistent z_I must also predict the next frame."""
    x_hat, x_hat_next = decode_fn(z_I, z_E, action, 0, True)
    return reconstruction_log_lik(x, x_hat, model.sigma_x), reconstruction_log_lik(x_next, x_hat_next, model.sigma_x)


def supervised_elbo(model, x, z_I_star, x_next, action, h=None):
    """L(x, z_I*), Eq. (8) -> ((B,), info):
    E_{q(z_E|x,z_I*)}[log p(x|z_I*, z_E) + log p(z_I*) + log p(z_E) - log q(z_E|x,z_I*)]
    = log p(x|z_I*, z_E) + log p(z_I*) - KL(q(z_E|x, z_I*) || N(0, I)), one sample of z_E, plus w_next x
    the next-frame term (_decode_terms). L trains the decoder (f_I^theta, renderer); U does not."""
    h = model.encoder(x) if h is None else h
    mu_E, logvar_E = model.encode_E(h, z_I_star)
    z_E = reparameterize(mu_E, logvar_E)
    log_lik, log_lik_next = _decode_terms(model.decoder, model, x, z_I_star, z_E, x_next, action)
    kl_E = gaussian_kl(mu_E, logvar_E)
    elbo = log_lik + std_normal_log_prob(z_I_star) - kl_E + model.w_next * log_lik_next
    return elbo, {"L_log_lik": log_lik, "L_kl_E": kl_E, "L_log_lik_next": log_lik_next}


def unsupervised_elbo(model, x, x_next, action, h=None):
    """U(x), Eq. (9) -> ((B,), info): E_q[log p(x|z_I, z_E) + log p(z_I) + log p(z_E) - log q(z_I, z_E|x)]
    = log p(x|z_I, z_E) - KL(q(z_I|x)||N(0,I)) - KL(q(z_E|x, mu_I)||N(0,I)), one sample of (z_I, z_E),
    plus w_next x the next-frame term. Stop-gradient (p3VAE): the decoder runs with its parameters
    detached (functional_call), so U never updates f_I^theta or the renderer but still trains the encoder."""
    h = model.encoder(x) if h is None else h
    mu_I, logvar_I = model.encode_I(h)
    mu_E, logvar_E = model.encode_E(h, mu_I)
    z_I, z_E = reparameterize(mu_I, logvar_I), reparameterize(mu_E, logvar_E)
    params = {**{n: p.detach() for n, p in model.decoder.named_parameters()}, **dict(model.decoder.named_buffers())}
    decode = (lambda *args: functional_call(model.decoder, params, args)) if model.stop_gradient else model.decoder
    log_lik, log_lik_next = _decode_terms(decode, model, x, z_I, z_E, x_next, action)
    kl_I, kl_E = gaussian_kl(mu_I, logvar_I), gaussian_kl(mu_E, logvar_E)
    elbo = log_lik - kl_I - kl_E + model.w_next * log_lik_next
    return elbo, {"U_log_lik": log_lik, "U_kl_I": kl_I, "U_kl_E": kl_E, "U_log_lik_next": log_lik_next}


def label_regression_loss(mu_I, z_I_star):
    """L_c(phi; z_I*) of Eq. (10): squared error of the encoder's mu_I against the label (normalised
    units, summed over the state's components) -> (B,). Regression, since our z_I are continuous."""
    return (mu_I - z_I_star).pow(2).sum(-1)


def physics_loss(model, z_I, mu_I_t, mu_I_next, action):
    """Physics loss P_tau of Alg. 1, line 7 -> (loss, info), from physics.py; each term reaches f_I^theta on all frames:
      w_constraint * constraint_loss(f_I^theta(z_I)), named violations of the decoded state, z_I ~ q;
    + w_ode * ||f_I^theta(mu_I(x_{t+1})) - RK4(f_I^theta(mu_I(x_t)), a_t)||^2 on real consecutive frames,
      each component over its data std so that puck, hand and joints weigh alike (ode_consistency_loss);
    + w_energy * energy_loss on the same pairs: Sec. 4.4's conservation-law bounds (the tasks' energy_terms)."""
    ph, f = model.physics, model.decoder.f_I_theta
    y_t, y_next = f(mu_I_t), f(mu_I_next)
    constraint = physics_module.constraint_loss(ph, f(z_I))
    ode = physics_module.ode_consistency_loss(ph, y_t, action, y_next, scale=f.state_std)
    energy = physics_module.energy_loss(ph, y_t, y_next)
    loss = model.w_constraint * constraint + model.w_ode * ode + model.w_energy * energy
    return loss, {"constraint": constraint.item(), "ode": ode.item(), "energy": energy.item()}


def p3vae_objective(model, batch):
    """L_Enhanced, Eq. (10), to minimise -> (loss, info): -alpha mean_s L(x, z_I*) - (1 - alpha) mean_u U(x)
    + lambda mean_s L_c + physics_loss, L and U with the next-frame term (Eq. 5, k = 1); means, not sums,
    so the value does not depend on how many labelled frames a batch holds. Weights (defaults) and why:
      alpha = 0.5 with half of every batch from the labelled 10% (labelled_share): equal weight per frame,
        as L, the only ELBO term that trains the decoder, must not be drowned by the unlabelled frames.
      lambda = 1e4: L_c is in normalised units^2 (sum over dim_I) while the log-likelihoods sum 21168 pixel
        values at 1/sigma_x^2 = 100, so with a small lambda U's gradient through a still-blank renderer
        drowns L_c; with 1e4 the labels steer mu_I while the renderer learns, then U refines it (an error
        of 0.01 std, ~1.5 mm, costs 1 nat, like the image evidence for a sub-pixel shift).
      w_constraint = w_ode = w_energy = 10: the terms are 0 on real frames and transitions, acting only
        where the encoder strays; a 0.1-std ODE mismatch costs 0.1, a 1 mm violation (200 per metre) 2:
        tie-breakers that do not fight the labels where the smooth ODE models the contacts imperfectly.
      w_next = 1: the next frame is a second observation of the same latent, weighted like x_t."""
    x, x1 = as_image_tensor(batch["image"]), as_image_tensor(batch["next_image"])
    a, lab = torch.as_tensor(batch["action"], dtype=torch.float32), torch.as_tensor(batch["labelled"]).bool()
    state = torch.as_tensor(batch["state"], dtype=torch.float32)
    h = model.encoder(x)  # (B, feat), shared by L, U, L_c and the physics loss
    mu_I, logvar_I = model.encode_I(h)
    terms, loss = {}, torch.zeros(())  # terms: the (B,) tensors whose batch means info reports
    if lab.any():
        z_star = model.normalise(state[lab][:, model.physics.z_index])  # (B_s, dim_I) labels z_I*
        L, L_info = supervised_elbo(model, x[lab], z_star, x1[lab], a[lab], h=h[lab])
        L_c = label_regression_loss(mu_I[lab], z_star)
        loss = loss - model.alpha * L.mean() + model.lam * L_c.mean()
        terms.update(L=L, L_c=L_c, **L_info)
    if (~lab).any():
        U, U_info = unsupervised_elbo(model, x[~lab], x1[~lab], a[~lab], h=h[~lab])
        loss = loss - (1.0 - model.alpha) * U.mean()
        terms.update(U=U, **U_info)
    # Alg. 1, l.7: physics loss on z_I ~ q(z_I|x) and on consecutive real frames (x_t, x_{t+1})
    mu_I_next = model.encode_I(model.encoder(x1))[0]
    phys, phys_info = physics_loss(model, reparameterize(mu_I, logvar_I), mu_I, mu_I_next, a)
    loss = loss + phys
    return loss, {**{k: v.mean().item() for k, v in terms.items()}, **phys_info, "loss": loss.item()}


def build_vae(method, env_name, camera_matrix, states, dim_E=2, physics_weights=(10.0, 10.0, 10.0),
              stop_gradient=True, rig_labels=False):
    """The image model of a method of pirig.METHODS, each with the p3-VAE's latent size |z_I| + dim_E (4 / 6 / 9 for
    reacher / pusher / pickplace at dim_E = 2; CC-RIG's z that size, plus a context c of half of it, at least 2:
    6 / 9 / 13 in all); states (N, S): the labels' normaliser. The ablations (pirig.Config):
    the p3-VAE's (w_constraint, w_ode, w_energy) and stop-gradient; rig_labels: RIG's beta-VAE with L_c."""
    ph = physics_module.PHYSICS[env_name]
    latent_dim = len(ph.z_index) + dim_E
    mean, std = state_normaliser(states[:, ph.z_index])
    if method == "pirig":
        w_c, w_o, w_e = physics_weights
        return P3VAE(env_name, camera_matrix, mean, std, dim_E=dim_E, w_constraint=w_c, w_ode=w_o,
                     w_energy=w_e, stop_gradient=stop_gradient)
    if method == "ccrig":
        # Half of the latent describes the episode's context x_0 (Nair et al. 2020 use 4 + 4 = 8 of 16)
        return ConditionalVAE(z_dim=latent_dim, context_dim=max(2, latent_dim // 2))
    return BetaVAE(latent_dim=latent_dim, labels=(mean, std, ph.z_index) if rig_labels else None)


# --- Training (plumbing) ----------------------------------------------------------------------
def prepare_data(data, labelled_fraction: float = 0.1, seed: int = 0):
    """Add `labelled` (a fixed random labelled_fraction of frames keep their state label) and `x0`
    (index of the first frame of each frame's episode, for CC-VAE) to an envs.collect dict."""
    data = dict(data)
    n, rng = len(data["image"]), np.random.default_rng(seed)
    if "labelled" not in data:
        data["labelled"] = np.zeros(n, bool)
        data["labelled"][rng.choice(n, max(1, int(round(labelled_fraction * n))), replace=False)] = True
    if "x0_index" not in data:
        starts = data.get("episode_start", np.r_[True, np.zeros(n - 1, bool)]).copy()
        starts[0] = True
        data["x0_index"] = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
    return data


def state_normaliser(states, min_std: float = 1e-3):
    """(mean, std) of states: the de-normalisation of f_I^theta (std floored)."""
    states = np.asarray(states, np.float64)
    return states.mean(0).astype(np.float32), np.maximum(states.std(0), min_std).astype(np.float32)


def make_batch(data, idx):
    """Rows idx of a prepared data dict -> dict of torch tensors (images stay uint8)."""
    keys = ("image", "next_image", "action", "state", "next_state", "labelled")
    batch = {k: torch.as_tensor(data[k][idx]) for k in keys if k in data}
    batch["x0"] = torch.as_tensor(data["image"][data["x0_index"][idx]])
    return batch


def batch_indices(data, batch_size, rng, labelled_share=None):
    """One epoch of index batches; with labelled_share, that share of each batch is labelled frames."""
    n = len(data["image"])
    if labelled_share is None:
        perm = rng.permutation(n)
        return [perm[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)] or [perm]
    lab, unl = np.flatnonzero(data["labelled"]), np.flatnonzero(~data["labelled"])
    n_lab = max(1, int(round(labelled_share * batch_size)))
    return [np.concatenate([rng.choice(lab, n_lab), rng.choice(unl, batch_size - n_lab)])
            for _ in range(max(1, n // batch_size))]


@torch.no_grad()
def vae_check(model, images, context=None, max_frames: int = 500, collapse_std: float = 0.05):
    """Posterior of up to max_frames (held-out) frames (context: a ConditionalVAE's x0) -> per dim std_mu (the code's
    spread over frames), mean_sigma, spread = sqrt(var(mu) + mean(sigma^2)) (the aggregate posterior's std, ~1 if it
    matches N(0, I)); recon_sq (squared error of decode(mu), summed over pixels); collapsed: max std_mu < collapse_std,
    all frames encode to ~one point (prior goals, latent distances meaningless); active: dims with std_mu >= 0.3."""
    was_training, idx = model.training, np.linspace(0, len(images) - 1, min(len(images), max_frames)).astype(int)
    model.eval()
    mu, lv, sq = [], [], []
    for b in np.array_split(idx, max(1, len(idx) // 250)):
        x = as_image_tensor(images[b])
        m, v = model.encode_dist(x) if context is None else model.encode_dist(x, context[b])
        mu.append(m), lv.append(v), sq.append((model.decode(m) - x).pow(2).flatten(1).sum(1))
    mu, lv = torch.cat(mu), torch.cat(lv)
    model.train(was_training)
    std_mu = mu.std(0)
    return {"std_mu": std_mu.numpy(), "mean_sigma": lv.mul(0.5).exp().mean(0).numpy(),
            "spread": (mu.var(0) + lv.exp().mean(0)).sqrt().numpy(), "recon_sq": torch.cat(sq).mean().item(),
            "collapsed": bool(std_mu.max() < collapse_std), "active": int((std_mu >= 0.3).sum())}


def train_vae(model, data, epochs: int, batch_size: int = 64, lr: float = 1e-3, log=print, seed: int = 0,
              warm_up=(100, 200)):
    """Adam on model.loss over `data` -> history (a dict per epoch, logged). A BetaVAE / ConditionalVAE's KL weight is
    0 for warm_up[0] steps (the encoder leaves the mean frame in ~50-100), then ramps linearly to 1 over warm_up[1]; it
    trains past `epochs` until that is done. The last row holds vae_check's `collapsed` on 500 training frames."""
    hold, ramp = warm_up
    data = prepare_data(data, seed=seed)
    fit_mean_image(model, data["image"])
    rng, opt = np.random.default_rng(seed), torch.optim.Adam(model.parameters(), lr=lr)
    history, t_start, steps, epoch = [], time.time(), 0, 0
    kl_warm_up = isinstance(model, (BetaVAE, ConditionalVAE))
    model.train()
    while epoch < epochs or (kl_warm_up and steps < hold + ramp):
        sums, count, t0, n_img = {}, 0, time.time(), 0
        for idx in batch_indices(data, batch_size, rng, getattr(model, "labelled_share", None)):
            model.kl_scale = min(1.0, max(0, steps - hold) / max(ramp, 1)) if kl_warm_up else 1.0
            loss, info = model.loss(make_batch(data, idx))
            opt.zero_grad()
            loss.backward()
            opt.step()
            for k, v in info.items():
                sums[k] = sums.get(k, 0.0) + v
            count, n_img, steps = count + 1, n_img + len(idx), steps + 1
        row = {k: v / max(count, 1) for k, v in sums.items()}
        row.update(epoch=epoch, images_per_s=n_img / max(time.time() - t0, 1e-9),
                   seconds=time.time() - t_start, steps=steps)
        history.append(row)
        epoch += 1
        if log is not None:
            terms = " ".join(f"{k} {row[k]:.4g}" for k in sorted(sums))
            log(f"[{type(model).__name__}] epoch {row['epoch']} | {terms} | {row['images_per_s']:.0f} img/s")
    sub = np.linspace(0, len(data["image"]) - 1, min(500, len(data["image"]))).astype(int)
    x0 = (data["image"][data["x0_index"][sub]],) if isinstance(model, ConditionalVAE) else ()
    if history:  # (vae_epochs = 0 trains nothing)
        history[-1]["collapsed"] = vae_check(model, data["image"][sub], *x0)["collapsed"]
    if log is not None and history and history[-1]["collapsed"]:
        log(f"[{type(model).__name__}] ENCODER COLLAPSED: every frame encodes to about one code (vae_check)")
    model.kl_scale = 1.0
    model.eval()
    return history
