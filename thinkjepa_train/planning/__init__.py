"""Planning with a world model (docs/planning.md): `solvers/` (a registry), `worlds` (what a planner
searches with: a trained rollout run, the env's simulator), `mpc` (the closed loop), `experiment` (the
`plan` command's episodes and records), `options` (the solvers' options, importable without torch)."""
