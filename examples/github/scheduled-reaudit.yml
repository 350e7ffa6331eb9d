# Re-audit nightly and whenever a new model is pushed, against the approved baseline.
# Copy to .github/workflows/ of the model's repository, which holds audit.toml, the model,
# audit-rules.toml and allowed_signers (the reviewers' public keys), and this folder's
# archive-branch.sh. The archive lives on the branch `audit-archive`, so --if-changed and
# the approved baseline carry over from run to run. A reviewer approves an entry with their
# own key (`audit archive approve audit-archive/archive ENTRY --key ~/.ssh/id_ed25519`,
# then commits and pushes the branch); this job can never approve anything itself.
name: trust-reaudit
on:
  schedule:
    - cron: "17 3 * * *"
  push:
    branches: [main]
    paths: ["models/**", "audit.toml", "audit-rules.toml"]
  workflow_dispatch: {}
permissions:
  contents: write          # push the audit-archive branch
concurrency:
  group: trust-reaudit     # one re-audit at a time appends to the archive
jobs:
  reaudit:
    runs-on: ubuntu-latest
    steps:
      - uses: actions/checkout@v4
      - name: Check out waste-audit, pinned to the release you vetted
        uses: actions/checkout@v4
        with:
          repository: your-org/waste-audit
          ref: v0.1.0        # a release tag or a commit sha, never a branch: the gate's
          path: .waste-audit # numbers change only when you move this line
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Install waste-audit from its repository
        run: pip install ./.waste-audit
      - name: Restore the archive from the audit-archive branch
        run: >
          bash archive-branch.sh restore audit-archive
          "https://x-access-token:${{ github.token }}@github.com/${{ github.repository }}"
      - name: Signing key of this job (attestations only; not in allowed_signers)
        env:
          KEY: ${{ secrets.AUDIT_ATTESTATION_KEY }}
        run: printf '%s\n' "$KEY" > "$RUNNER_TEMP/attest_key" && chmod 600 "$RUNNER_TEMP/attest_key"
      - name: Re-audit against the approved baseline
        run: >
          audit run --config audit.toml --rules audit-rules.toml --out audit-out --quiet
          --archive audit-archive/archive --allowed-signers allowed_signers
          --if-changed --gate --junit audit-out/gate.xml --sign "$RUNNER_TEMP/attest_key"
      - name: Verify the archive (files, log, every approval's signature)
        if: always()
        run: audit archive verify audit-archive/archive --allowed-signers allowed_signers
      - name: Save the archive to the audit-archive branch
        if: always()
        run: bash archive-branch.sh save audit-archive
      - name: A skipped re-audit (--if-changed) re-judged the latest archived audit; upload that one
        if: always()
        run: >
          test -f audit-out/results.json || { mkdir -p audit-out &&
          cp -rn "$(ls -d audit-archive/archive/0*/ | tail -n 1)". audit-out/; }
      - name: Publish the gate's JUnit file (one test case per rule, on the checks page)
        if: always()
        uses: mikepenz/action-junit-report@v4
        with:
          report_paths: audit-out/gate.xml
      - name: Upload the audit (report.html, results.json, items.parquet)
        uses: actions/upload-artifact@v4
        if: always()
        with:
          name: trust-audit
          path: audit-out/
