"""Residual attribution: which effect of the library, if any, does the model lack?

Input: the measured counts and the synthetic counts rendered from the model
(with its own noise realisation), both ``(lines, samples, bands)`` with their
dark (shutter-closed) lines, and the ``sim.effects.Context`` of the model.

Method:

1. *Co-register* the open lines by cross-correlating the band-mean images
   (integer peak, parabolic sub-pixel refinement); reported, and the line shift
   seeds the ``pose_lag`` fit.
2. *Whiten* the residual ``measured - model`` with the band covariance of the
   residual's own dark lines (both noise realisations, ``sim.sensor
   .covariance_from_dark``), so one whitened residual is one unit of noise.
   The dark lines stay in every fit: they carry no scene, so an additive
   signal there is bias, and one only in the open lines is stray light.
3. For each candidate effect fit its parameters inside their physical bounds
   (``scipy.optimize.least_squares`` on the whitened residual), score it by
   BIC on an honest sample size and by spatially blocked 2-fold
   cross-validation, and add the best one that earns its parameters
   (``delta_bic > bic_threshold`` AND a held-out improvement AND a chi2/dof
   gain of at least ``min_chi2_gain``); refit all chosen effects jointly;
   repeat until chi2/dof is within noise of 1 or nothing earns its place;
   then drop any chosen effect whose drop-one delta BIC no longer passes.
   A large scan (over ``FIT_PX`` usable pixels) is searched, refitted and
   given its intervals on ``fit_lines``: blocks of whole lines spread over the
   scan that hold about ``FIT_PX`` usable pixels, and some of each dark
   region's lines (``diagnostics["fit_lines"]`` says how many). The localised
   misfits, the twin after and the residual's report see every pixel.
   The model's own error (its finite sampling at mixed pixels), when given
   per pixel with its band covariance, is added to the noise in the whitening.
   The honest sample size: with ``phi`` the chi2/dof left after the fit and
   ``A`` the correlation area (integrated autocorrelation along lines times
   along samples) of that residual, ``delta_bic = delta_SSR / (phi A) - k
   ln(n / A)``; a residual still full of structure earns little. A parameter's
   95 % interval takes the larger of that model's standard deviation and a
   block-robust (cluster sandwich) one over square blocks of pixels, which
   holds the twin's own errors that are correlated in space (``_block_cov``).
4. *Localised* misfits (objects the model lacks) are found RX-like: the local
   3 x 3 mean of the whitened residual vectors, its squared norm against the
   chi-square tail at a family-wise false-alarm rate, hysteresis-grown blobs,
   each kept if its own delta BIC passes. They are reported with position and
   mean residual spectrum, masked, and the global selection is redone without
   them.
5. The noise scale is tested on the dark lines (measured against the
   declared covariance, or against the synthetic's dark lines).
6. What is left is *unexplained* when chi2/dof stays above 1 or the open
   lines keep a significant mean residual spectrum; it is described by where
   it lives (lines, samples, bands, material, shutter state) and its spectral
   shape, never handed to the nearest effect.

The synthetic's noise: an effect that reshapes noise (blur, shift, gain)
applied to a noisy synthetic also reshapes its noise, which biases a fit
toward smoothing. Pass ``synthetic_noise`` (the noise the twin was rendered
with) and effects act on the noise-free synthetic, exactly. Without it the
expected change of the noise term is subtracted by Monte Carlo and the
selection threshold is raised by three standard deviations of that term.


The package by job: ``settings`` (the library, gates and result), ``fit`` (the problem and its fits),
``select`` (the lines a large scan is fitted on, and the forward/backward search), ``blobs`` (missing objects),
``diagnostics`` (what is left, and the unexplained test) and ``search`` (``attribute`` itself).
"""

from validation.attribution.fit import BLOCK_PX, _block_cov, coregister, delta_bic
from validation.attribution.search import NUISANCE, attribute
from validation.attribution.select import FIT_PX, fit_lines
from validation.attribution.settings import ALL, AttributionResult, Relevance, SearchSettings

__all__ = ["ALL", "BLOCK_PX", "NUISANCE", "FIT_PX", "AttributionResult", "Relevance", "SearchSettings",
           "_block_cov", "attribute", "coregister", "delta_bic", "fit_lines"]
