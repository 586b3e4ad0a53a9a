"""Model export: ONNX for range-view and BEV models (``lidarseg_cli.export.onnx``)."""
