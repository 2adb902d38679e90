site_name: auvjax
site_description: A pure-JAX, vectorised TD3 compensator on top of backstepping AUV trajectory tracking
docs_dir: docs
# the site is built outside the repository by .ci/run (--site-dir); a plain `mkdocs build` writes site/ (git-ignored)
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
# docs/results is a symlink to experiments/results: the study pages link their data and figures there, and a
# missing file fails the strict build. The results' raw files are served as they are, not rendered.
exclude_docs: |
  results/**/*.jsonl
  results/**/*.csv
  results/**/*.msgpack
  results/**/*.txt
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            show_root_heading: true
            members_order: source
            docstring_style: google
            show_if_no_docstring: false
            heading_level: 2
nav:
  - Home: index.md
  - Concepts: concepts.md
  - Design choices: design.md
  - Commands: cli.md
  - Crash safety and resume: reliability.md
  - Sweeps and scaling out: sweeps.md
  - Performance: performance.md
  - Notebooks: notebooks.md
  - Navigation filter: navigation.md
  - Gymnasium, ONNX, TensorBoard: ecosystem.md
  - Studies:
      - studies/index.md
      - The heading bifurcation: studies/heading_bifurcation.md
      - Table 1: studies/paper_table1.md
      - The default run: studies/default_run.md
      - Strong baselines: studies/baselines.md
      - Robustness: studies/robustness.md
      - Many paths: studies/path_suite.md
      - Smooth compensation: studies/smoothness.md
      - Sample efficiency: studies/sample_efficiency.md
      - Final quality: studies/final_quality.md
      - Against sbx: studies/peers.md
      - Kill and resume: studies/kill_resume.md
      - Bad inputs: studies/bad_inputs.md
      - Residual sized to its base: studies/residual.md
  - Decisions: decisions.md
  - API reference: api.md
