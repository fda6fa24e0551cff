# CSV files: <run>/csv/metrics.csv and hparams.yaml.
csv:
  _target_: lightning.pytorch.loggers.CSVLogger
  save_dir: ${paths.output_dir}
  name: csv
  version: ""
