# The documentation site: `pip install -e '.[docs]' && mkdocs build --strict` writes site/.
# MkDocs + Material + mkdocstrings rather than Sphinx (SB3's choice): it reads the Markdown the
# project already has (README, docs/, the lab notes) and needs no reStructuredText.
site_name: td3walker
site_description: TD3 that teaches BipedalWalker to walk, faithful to the paper, fast on a CPU
docs_dir: docs
strict: true
use_directory_urls: false  # pages as NAME.html, so site/index.html opens and links work without a server

theme:
  name: material
  font: false  # the system's fonts: the site makes no request for them
  features:
    - content.code.copy
    - navigation.sections
    - toc.follow

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The paper: paper.md
  - User guide: guide.md
  - Config reference: config.md
  - Python API: api.md
  - Export to ONNX: export.md
  - Benchmarks: benchmarks.md
  - What we tried: tried.md
  - Lab notes: notes/results.md
  - Changelog: changelog.md

plugins:
  - search
  - offline  # search that works from site/index.html opened as a file
  - mkdocstrings:
      handlers:
        python:
          paths: [.]  # read td3walker's source statically: building the docs never imports JAX
          options:
            docstring_style: sphinx
            show_source: true
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            heading_level: 3

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.highlight
  - pymdownx.superfences

extra_javascript:
  - javascripts/mathjax.js  # MathJax's settings for arithmatex; without the network the LaTeX shows as text
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
