"""Quality runs: fuzzing of the parsers and a memory soak of repeated predict calls."""
