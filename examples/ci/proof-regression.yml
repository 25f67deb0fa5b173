# Proof regression for fpl-verify certificates: copy to .github/workflows/ in your repository.
#
# Every certificate under proofs/ names the policy file it proves (with its sha256) and the
# problem's hash. `fpl-verify recheck proofs/` re-proves every obligation from the files alone
# (no synthesis) and exits non-zero if a proof broke (1), a policy or problem changed since the
# proof (3: regenerate it with `fpl-verify check POLICY --certificate proofs/NAME.cert.json`),
# or a solver failed or timed out (4).
name: proof-regression

on:
  push:
  pull_request:

jobs:
  recheck:
    runs-on: ubuntu-latest
    timeout-minutes: 20
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install fpl-verify
        run: python -m pip install fpl-verify   # or: pip install -e . in the toolkit's own repo
      - name: Re-check every certificate
        run: fpl-verify recheck proofs/
