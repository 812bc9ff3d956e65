"""A closed-loop run's records, one module per concern: `recorder` (writing `steps.jsonl` and
`summary.json` as the run goes; `StepRecord`), `run_folder` (what a new run does with a folder that
holds one: resume, overwrite or refuse), `summary` (`RunSummary` and its statistics), `provenance`,
`steps_csv` (flat columns), `analysis` (`load_run`: pandas) and `json_files` (strict JSON, written whole)."""
