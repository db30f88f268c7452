# Learning curves: after every validation, learning_curve.csv and .png in the run folder (box Acc@50, mask
# mIoU, camera position and rotation error against the optimizer step, the tile-centre / identity levels
# dashed, and the losses).
learning_curve:
  _target_: gageo.viz.learning_curve.LearningCurveCallback
  dirpath: ${paths.output_dir}
  plot: true
