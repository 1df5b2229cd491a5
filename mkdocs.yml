site_name: fgsf
site_description: Fisher-guided selective forgetting against the primacy bias in deep RL
repo_url: https://github.com/fgsf/fgsf
docs_dir: docs
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [python]
          options:
            docstring_style: google
            show_source: false
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
exclude_docs: |
  hooks.py
  examples/
nav:
  - Home: index.md
  - Kernel:
      - The kernel API: kernel.md
      - In your own training loop: own-loop.md
  - Harness:
      - Train, study, report, plot: harness.md
      - fgsf train settings: reference/train.md
      - Methods: reference/methods.md
      - Studies: reference/studies.md
      - metrics.csv: reference/metrics.md
      - Add a method: add-a-method.md
      - Your own environment: own-env.md
  - Results:
      - Priming: results/priming/README.md
      - Priming, stronger FGSF: results/priming-lam/README.md
      - Dose by dose: results/dose/README.md
      - High replay ratio: results/high-rr/README.md
      - Selective S&P: results/selective/README.md
      - The thesis on its tasks: results/thesis/README.md
  - Research notes: research/notes.md
  - Benchmarks: benches/README.md
  - Development: development.md
