site_name: torchrl-adventurer
site_description: TorchRL components for novelty-driven exploration (Adventurer, Liu & Liu, arXiv 2503.18612)
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - toc.follow

nav:
  - Home: index.md
  - Recipe and config: recipe.md
  - Design: design.md
  - Results: results.md
  - Performance: performance.md
  - Earlier performance: performance_history.md
  - Testing: testing.md
  - API reference: api.md
  - Earlier results: history.md
  - Changelog: changelog.md

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_if_no_docstring: false
            show_root_heading: true
            show_root_toc_entry: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
            show_submodules: false
            merge_init_into_class: true
            show_signature_annotations: false
            separate_signature: false

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
