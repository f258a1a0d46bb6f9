"""Writes models/test/depth-tiny.onnx: a stand-in for Depth Anything V2 (metric) with its
signature — input `pixel_values` f32 [1, 3, H, W] (ImageNet-normalised RGB, H and W free),
output `predicted_depth` f32 [1, H, W] — whose answer is known in closed form: a 1×1
convolution with weights (std_R, 0, 0) and bias mean_R undoes the red channel's
normalisation, so the output is the picture's raw red value in [0, 1] at every pixel (green and
blue do not count: a swapped channel order shows). The depth provider's tests check the
pre-processing (resize to multiples of 14, RGB order, normalisation), the post-processing
(resize back, scale) and the loader against it.

    python3 models/tools/depth_test_model.py   # needs only the `onnx` package (no torch)
"""

import pathlib

import onnx
from onnx import TensorProto, helper

MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]


def main():
    w = helper.make_tensor("w", TensorProto.FLOAT, [1, 3, 1, 1], [STD[0], 0.0, 0.0])
    b = helper.make_tensor("b", TensorProto.FLOAT, [1], [MEAN[0]])
    axes = helper.make_tensor("axes", TensorProto.INT64, [1], [1])
    conv = helper.make_node("Conv", ["pixel_values", "w", "b"], ["red"], kernel_shape=[1, 1])
    squeeze = helper.make_node("Squeeze", ["red", "axes"], ["predicted_depth"])
    graph = helper.make_graph(
        [conv, squeeze],
        "depth-tiny",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, "height", "width"])],
        [helper.make_tensor_value_info("predicted_depth", TensorProto.FLOAT, [1, "height", "width"])],
        initializer=[w, b, axes],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="piggyback")
    model.ir_version = 8
    onnx.checker.check_model(model)
    out = pathlib.Path(__file__).resolve().parents[1] / "test" / "depth-tiny.onnx"
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(model, out)
    print(out)


if __name__ == "__main__":
    main()
