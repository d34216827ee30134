"""Semantic scene completion of 64^3 sub-maps: the network, its training and its inference.

Modules, one concern each: `layers` (gated convolution, Res3D), `network` (the generator and its
ablation variants), `chunked_head` (its 1x1x1 head for fast CPU inference), `discriminator`
(spectral-norm PatchGAN), `losses`, `checkpoint`, `shards` (the training-data format), `crops`
(training samples), `trainer` (one optimiser step), `train` (the budgeted, resumable loop),
`curve` (the training-curve PNG), `predictor` (`Completer`, numpy in and out), `evaluate`
(confusion matrices over a split) and `synthetic` (small blocky sub-maps for tests and smoke runs).

Nothing is imported here, so that the data generator can use `shards` without importing torch.
"""
