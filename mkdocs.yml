site_name: reachopt
site_description: Learn neural-network control policies that relaxed (CROWN) verification can prove, and certify them.
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      primary: indigo

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials: tutorials.md
  - Concepts:
      - The method: concepts/method.md
      - Sets: concepts/sets.md
      - Specifications: concepts/specs.md
      - Verifiers: concepts/verifiers.md
      - Soundness and tolerances: concepts/soundness.md
      - What a certificate proves: concepts/certificates.md
      - Invariance certificates: concepts/invariance.md
      - "Tighter sets: unroll or refine": concepts/tighter-sets.md
      - Sampled-data loops: concepts/sampled-data.md
      - "Taylor-model sets": concepts/taylor-models.md
  - How-to guides:
      - Bring your own system: how-to/own-system.md
      - Bring your own controller: how-to/own-controller.md
      - Train and resume: how-to/train-and-resume.md
      - Certify a policy: how-to/certify.md
      - Compare verifiers: how-to/compare.md
      - Problem files (reachopt verify): how-to/problem-files.md
      - "Train or repair for a problem file": how-to/train-for-a-problem.md
      - Scale out on Ray: how-to/scale-out.md
  - Paper results: results.md
  - Benchmarks: benchmarks.md
  - ARCH-COMP suite: arch-comp.md
  - Trained controllers: trained.md
  - Architecture: architecture.md
  - API reference:
      - Overview: reference/index.md
      - Errors and names: reference/base.md
      - Sets: reference/sets.md
      - Systems: reference/systems.md
      - Policies: reference/policies.md
      - Controllers from files: reference/io.md
      - Primitives: reference/primitives.md
      - Graph capture: reference/graph.md
      - Validated integration: reference/integration.md
      - Taylor models: reference/taylor.md
      - Bounds: reference/bounds.md
      - Reach and the engine: reference/reach.md
      - Verifiers: reference/verifiers.md
      - Specifications: reference/specs.md
      - Executors: reference/parallel.md
      - Certification: reference/certify.md
      - Training: reference/training.md
      - Plotting: reference/plotting.md
      - Workflows: reference/workflows.md
      - Command line: reference/cli.md

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # the core documents related parameters together ("dtype, device: ..."), which griffe cannot map
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 2
            filters: ["!^_"]
            show_if_no_docstring: false

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.inlinehilite
