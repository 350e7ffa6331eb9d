# Re-audit nightly and whenever a new model is pushed; cheap when nothing changed
# (--if-changed compares the model's sha256 and the data fingerprint with the archive).
name: trust-reaudit
on:
  schedule:
    - cron: "17 3 * * *"
  push:
    branches: [main]
    paths: ["models/**"]
  workflow_dispatch: {}
jobs:
  reaudit:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - run: pip install waste-audit
      - name: Re-audit against the approved baseline
        run: >
          audit run --config audit.toml --out audit-out --quiet --archive audit-archive
          --if-changed --gate --junit audit-out/gate.xml
      - name: Verify the archive's hash chain
        run: audit archive verify audit-archive
      - uses: actions/upload-artifact@v4
        if: always()
        with:
          name: audit-archive
          path: audit-archive/
