"""The fuzz tests' helpers (fuzz_profile, mutate) are modules of this folder."""
