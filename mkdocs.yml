site_name: uaq-monitor
site_description: A runtime out-of-distribution monitor for deep Q-learning agents.
docs_dir: docs
# A local build is `mkdocs build --strict` (tests/docs/test_site.py runs it); the site is static.
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest
markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
  - pymdownx.arithmatex:
      generic: true
plugins:
  - search
  - gen-files:
      scripts:
        - docs/gen_reference.py
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            separate_signature: true
            show_signature_annotations: true
exclude_docs: |
  gen_reference.py
nav:
  - Home: index.md
  - Concepts:
      - The energy score: concepts/energy.md
      - The threshold and its guarantee: concepts/threshold.md
      - The guarded step: concepts/guarded-step.md
      - The shift alarm: concepts/shift-alarm.md
  - Guides:
      - Your own agent: guides/own-agent.md
      - Training and a custom env: guides/custom-env.md
      - Serving and Kubernetes: guides/serving.md
      - Prometheus and Grafana: guides/monitoring.md
      - Atari: guides/atari.md
  - Reference:
      - CLI: reference/cli.md
      - Python API: reference/python.md
      - HTTP API: reference/http.md
      - Metrics: reference/metrics.md
      - Settings: reference/settings.md
      - Layout of the repository: reference/layout.md
  - Results:
      - results/README.md
      - Summary: results/summary.md
      - The paper's tables:
          - Table 11, CartPole-v0, 20 seeds: results/table11-CartPole-v0-20seeds.md
          - Table 11, CartPole-v1, 20 seeds: results/table11-CartPole-v1-20seeds.md
          - Table 11, CartPole-v0, 10 seeds: results/table11-CartPole-v0-10seeds.md
          - Table 11, CartPole-v1, 10 seeds: results/table11-CartPole-v1-10seeds.md
          - Table 11, CartPole-v0, 5 seeds: results/table11-CartPole-v0.md
          - Table 11, CartPole-v1, 5 seeds: results/table11-CartPole-v1.md
          - A2C and PPO, CartPole-v0: results/table11-actor-critic-CartPole-v0.md
          - A2C and PPO, CartPole-v1: results/table11-actor-critic-CartPole-v1.md
          - Figure 1, the chain world: results/figure1-chain.md
          - Atari Table 1: results/atari-table1.md
          - Atari Table 2: results/atari-table2.md
          - Atari on SB3's frames, Pong: results/atari-evaluator-Pong.md
          - Atari in-game shifts, Pong: results/atari-shifts-Pong.md
      - Ablations:
          - CartPole-v0: results/ablations-CartPole-v0.md
          - Lambda 0.5 on fresh seeds: results/ablations-CartPole-v0-lambda-fresh.md
          - Lambda 0.5 on CartPole-v1: results/ablations-CartPole-v1-lambda.md
          - OOD sources, CartPole-v0: results/ood-sources-CartPole-v0.md
          - OOD sources, CartPole-v1: results/ood-sources-CartPole-v1.md
          - Atari crops, Pong: results/ablations-atari-Pong.md
          - Retrofit of SB3 agents: results/finetune-sb3-CartPole-v1.md
      - Shifts and the alarm:
          - The demo: results/demo.md
          - Realistic shifts, CartPole: results/shifts.md
          - Realistic shifts, fresh seeds: results/shifts-eval80000.md
          - Realistic shifts, alarm at confidence 0.95: results/shifts-confidence0.95.md
          - Realistic shifts, confidence 0.95 on 4,000 episodes: results/shifts-obs-noise-confidence0.95-4000.md
          - The same, deterministic and force jitter: results/shifts-deterministic-force-jitter-confidence0.95-4000.md
          - Acrobot: results/worlds-Acrobot-v1.md
          - LunarLander: results/worlds-LunarLander-v3.md
          - LunarLander, ridge model: results/worlds-LunarLander-v3-ridge.md
          - LunarLander, ensemble model: results/worlds-LunarLander-v3-ensemble.md
          - LunarLander, alarm at confidence 0.95: results/worlds-LunarLander-v3-confidence0.95.md
          - DEXTER's benchmark: results/peers.md
          - DEXTER's benchmark, Strong noise: results/peers-strong.md
          - Calibration coverage: results/calibration-coverage.md
          - Alarm coverage: results/alarm-coverage.md
          - Alarm coverage, LunarLander: results/alarm-coverage-LunarLander-v3.md
          - The price of guarding: results/guard-price.md
      - Speed:
          - Guard latency: results/guard-latency.md
          - Service load: results/service-load.md
          - Service overload: results/service-overload.md
          - Service overload, single observations: results/service-overload-single.md
          - Service goodput: results/service-goodput.md
          - Training speed, 1 thread: results/train-speed-1thread.md
          - Training speed, 2 threads: results/train-speed-2threads.md
          - Atari training speed: results/atari-speed.md
