site_name: barrax
site_description: Learn, use and verify barrier certificates for safe reinforcement learning, in JAX
docs_dir: docs
site_dir: .site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - admonition
  - tables
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            heading_level: 3
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Methods:
      - Safe value functions: methods/svf.md
      - CRABS: methods/crabs.md
      - Soft barriers: methods/soft-barriers.md
      - Constrained-RL baselines: methods/baselines.md
      - Verification: methods/verification.md
  - Safety filters: filters.md
  - Long runs and sweeps: long-runs.md
  - Tracking: tracking.md
  - Devices: devices.md
  - Systems: systems.md
  - Your own system: your-own-system.md
  - API reference: api.md
  - Design decisions: design-decisions.md
  - Benchmarks: benchmarks.md
  - Development: development.md
  - Results:
      - Overview: results/index.md
      - crabs-fig2 (quick): results/crabs-fig2-quick.md
      - softbarrier-table1 (quick): results/softbarrier-table1-quick.md
      - svf-cartpole-ablation (quick): results/svf-cartpole-ablation-quick.md
      - svf-fig3 (quick): results/svf-fig3-quick.md
      - svf-fig4 (quick): results/svf-fig4-quick.md
      - svf-table1 (quick): results/svf-table1-quick.md
      - svf-table3 (quick): results/svf-table3-quick.md
      - verify-table (quick): results/verify-table-quick.md
  - Notes:
      - Status: notes/status.md
      - SVF online: notes/svf-online-results.md
      - SVF offline: notes/svf-offline-results.md
      - Offline SVF notes: notes/svf-offline.md
      - CRABS: notes/crabs-results.md
      - Soft barriers: notes/soft-barrier-results.md
      - Verification: notes/verification-results.md
      - Speed: notes/speed.md
      - Baselines: notes/baselines.md
