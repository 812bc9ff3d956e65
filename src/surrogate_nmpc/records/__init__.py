"""A closed-loop run's records, one module per concern: `steps` (`StepRecord`, one line of
`steps.jsonl`, and reading them back), `recorder` (`RunRecorder`: writing the steps and
`summary.json` as the run goes), `summary` (`RunSummary`, built in one place, and its statistics),
`run_folder` (what a new run does with a folder that holds one: resume, overwrite or refuse),
`provenance`, `steps_csv` (flat columns), `analysis` (`load_run`: pandas) and `json_files` (strict
JSON, written whole)."""
