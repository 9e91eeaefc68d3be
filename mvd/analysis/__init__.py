"""Analysis of finished runs: the paper's result figures and its saliency maps.

- `mvd.analysis.plot`: `collect(run_dirs) -> FigureData` (the numbers behind the lines), then
  `draw(data) -> Figure` and `save_figure` (``mvd-cluster plot``).
- `mvd.analysis.saliency`: `saliency_maps(agent_or_policy, obs, cameras)` (Integrated Gradients
  with SmoothGrad-Squared through the shared and the private representation), then
  `draw_saliency` (``mvd-cluster saliency``).

The submodules are not imported here: plotting needs no torch, saliency needs captum.
"""
