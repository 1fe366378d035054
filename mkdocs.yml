site_name: fsn-plugin
site_description: FlexiSteps Network retrofitted onto existing trajectory predictors
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
hooks:
  - tools/docs_pages.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [., adapters]
          options: {show_source: false, docstring_style: google, show_root_heading: true}
nav:
  - Home: index.md
  - Tutorial: adapter_tutorial.md
  - Hooks: hooks.md
  - Protocol: protocol.md
  - Strategies: strategies.md
  - Report: report.md
  - Data: data.md
  - Backbones: [hivt.md, hpnet.md]
  - Design: design.md
  - Scale: scale.md
  - Benchmarks: benchmarks.md
  - Testing: testing.md
  - Reference:
      - Config: reference/config.md
      - CLI: reference/cli.md
      - API: reference/api.md
  - Results:
      - Demo: results/demo.md
      - HiVT, Argoverse 1: results/hivt_av1_cpu.md
      - HiVT, INTERACTION: results/hivt_interaction_cpu.md
      - HPNet, Argoverse 1: results/hpnet_av1_cpu.md
      - HPNet, INTERACTION: results/hpnet_interaction_cpu.md
      - HPNet, INTERACTION, refined: results/hpnet_interaction_refine_cpu.md
      - HiVT, strategies: results/hivt_av1_compare_cpu.md
