"""Benchmarks of HierVLA against LeRobot's SmolVLA and Diffusion Policy (`hiervla-bench`, see `cli`).

Light on purpose: importing the package imports nothing heavy; `cli.main` pulls in torch/lerobot.
Modules: `timing` (stats, threads, RSS), `baselines` (SmolVLA / Diffusion Policy + shared timed loops),
`hiervla` (our policy), `report` (markdown + plot), `cli` (the command).
"""
