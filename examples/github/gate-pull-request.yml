# Gate pull requests on the trust audit: copy to .github/workflows/ in the model's repository.
# Fails the check when a `fail` rule of audit-rules.toml breaks; JUnit results show per rule.
name: trust-audit-gate
on:
  pull_request:
    paths: ["models/**", "audit.toml", "audit-rules.toml"]
jobs:
  gate:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - name: Check out waste-audit (pinned)
        uses: actions/checkout@v4
        with:
          repository: your-org/waste-audit
          ref: main
          path: .waste-audit
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install waste-audit from its repository
        run: pip install ./.waste-audit
      - name: Audit and gate
        run: >
          audit run --config audit.toml --out audit-out --quiet
          --gate --rules audit-rules.toml --junit audit-out/gate.xml
      - name: Publish gate results
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: trust-audit
          path: audit-out/
