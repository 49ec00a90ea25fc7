"""Calibration files of other tools (flowmotion.io.calibration_formats): Kalibr camchain YAML,
COLMAP cameras.txt, ROS camera_info YAML, and the writers, through real files and load_camera.

- round trips of every format x the models it can hold, and refusals of those it cannot;
- literal files in the layout the tools write (Kalibr's docs, COLMAP's docs and writer,
  camera_calibration's ost.yaml, camera_calibration_parsers, rostopic / ros2 topic echo);
- the distortion formulas of COLMAP (src/colmap/sensor/models.h) and Kalibr (aslam_cv's
  RadialTangentialDistortion / EquidistantDistortion), transcribed here, against Camera.pixels;
- refusals: each a CameraError whose message names the problem.
"""

import re
import textwrap

import cv2
import numpy as np
import pytest

from flowmotion.errors import CameraError
from flowmotion.io.calibration_formats import (COLMAP_MODELS, detect_format, read_colmap, read_kalibr, read_ros,
                                               to_colmap, to_json, to_kalibr, to_opencv_yaml, to_ros)
from flowmotion.io.camera import Camera, load_camera


def K(fx, fy, cx, cy, skew=0.0):
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# Realistic calibrations with digits to the last place (a round trip must keep all of them).
CAMERAS = {
    "plain_f": Camera(K(612.2512345678901, 612.2512345678901, 319.87654321, 239.1234567), [0, 0, 0, 0, 0], 640, 480),
    "plain_fxfy": Camera(K(612.2512345678901, 611.7498765432101, 319.87654321, 239.1234567), np.zeros(5), 640, 480),
    "radial1": Camera(K(1459.318273645, 1459.318273645, 959.72, 539.41), [-0.1123456789, 0, 0, 0, 0], 1920, 1080),
    "radial2": Camera(K(1459.318273645, 1459.318273645, 959.72, 539.41), [-0.1123456789, 0.0234567891, 0, 0, 0],
                      1920, 1080),
    "radtan4": Camera(K(461.6291234567, 460.1521234567, 362.6801234567, 246.0491234567),
                      [-0.27695497, 0.06712482, 0.00087538, 0.00011556], 752, 480),
    "radtan5": Camera(K(485.4324189371, 486.1897643821, 326.4123489729, 242.7301245871),
                      [-0.33491232045, 0.11740914618, 0.00093410238, -0.00110523184, -0.0183726454], 640, 480),
    "rational8": Camera(K(485.4324189371, 486.1897643821, 326.4123489729, 242.7301245871),
                        [0.4123, -0.0871, 0.00093410238, -0.00110523184, 0.0021, 0.7345, -0.0412, 0.0113], 640, 480),
    "prism12": Camera(K(485.4324189371, 486.1897643821, 326.4123489729, 242.7301245871),
                      [0.4123, -0.0871, 0.0009341, -0.0011052, 0.0021, 0.7345, -0.0412, 0.0113, 1.2e-4, -3.4e-5,
                       5.6e-5, -7.8e-6], 640, 480),
    "tilt14": Camera(K(485.4324189371, 486.1897643821, 326.4123489729, 242.7301245871),
                     [0.4123, -0.0871, 0.0009341, -0.0011052, 0.0021, 0.7345, -0.0412, 0.0113, 1.2e-4, -3.4e-5,
                      5.6e-5, -7.8e-6, 0.0012, -0.0007], 640, 480),
    "skew": Camera(K(612.25, 611.75, 319.5, 239.25, skew=0.3125), [-0.21, 0.043, 0.0012, -0.0007, 0.0], 640, 480),
    "fisheye": Camera(K(190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504),
                      [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182],
                      512, 512, model="fisheye"),
}
CAN_HOLD = {  # format -> the cameras it holds exactly (the others are refused by the writer)
    "kalibr": {"plain_f", "plain_fxfy", "radial1", "radial2", "radtan4", "fisheye"},
    "colmap": {"plain_f", "plain_fxfy", "radial1", "radial2", "radtan4", "radtan5", "rational8", "fisheye"},
    "ros": set(CAMERAS),
    "opencv": set(CAMERAS) - {"fisheye"},
    "json": set(CAMERAS),
}
WRITERS = {"kalibr": (to_kalibr, "camchain.yaml"), "colmap": (to_colmap, "cameras.txt"), "ros": (to_ros, "ost.yaml"),
           "opencv": (to_opencv_yaml, "calibration.yaml"), "json": (to_json, "camera.json")}


def same_camera(a: Camera, b: Camera, atol=1e-12):
    n = max(a.dist.size, b.dist.size)
    pad = lambda d: np.concatenate([d, np.zeros(n - d.size)])  # noqa: E731 (4 = 5 with k3 = 0)
    assert a.model == b.model and (a.width, a.height) == (b.width, b.height)
    np.testing.assert_allclose(a.K, b.K, rtol=0, atol=atol)
    np.testing.assert_allclose(pad(a.dist), pad(b.dist), rtol=0, atol=atol)


def write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("fmt", WRITERS)
@pytest.mark.parametrize("name", CAMERAS)
def test_round_trip_through_file(tmp_path, fmt, name):
    """Write, load_camera, compare: the same K and distortion to 1e-12 (repr-exact numbers;
    COLMAP's +-0.5 px costs at most an ulp) where the format holds the camera, a CameraError
    from the writer where it does not."""
    writer, filename = WRITERS[fmt]
    cam = CAMERAS[name]
    if name not in CAN_HOLD[fmt]:
        with pytest.raises(CameraError, match=r"skew|k3|thin-prism|radtan|no model field"):
            writer(cam)
        return
    back = load_camera(write(tmp_path, filename, writer(cam)))
    same_camera(back, cam)
    assert back.source == str(tmp_path / filename)


@pytest.mark.parametrize("fmt", ["kalibr", "colmap"])
def test_round_trip_of_several_cameras_with_selection(tmp_path, fmt):
    cams = [CAMERAS["radtan4"], CAMERAS["fisheye"], CAMERAS["plain_fxfy"]]
    writer, filename = WRITERS[fmt]
    path = write(tmp_path, filename, writer(cams))
    names = ["cam0", "cam1", "cam2"] if fmt == "kalibr" else ["1", "2", "3"]
    for name, cam in zip(names, cams):
        back = load_camera(f"{path}#{name}")
        same_camera(back, cam)
        assert back.source == f"{path}#{name}"
    with pytest.raises(CameraError, match=rf"holds 3 cameras \({', '.join(names)}\); choose one with .*#{names[0]}"):
        load_camera(path)


@pytest.mark.parametrize("name, model", [("plain_f", "SIMPLE_PINHOLE"), ("plain_fxfy", "PINHOLE"),
                                         ("radial1", "SIMPLE_RADIAL"), ("radial2", "RADIAL"), ("radtan4", "OPENCV"),
                                         ("radtan5", "FULL_OPENCV"), ("rational8", "FULL_OPENCV"),
                                         ("fisheye", "OPENCV_FISHEYE")])
def test_colmap_writer_picks_the_smallest_exact_model(name, model):
    line = to_colmap(CAMERAS[name], camera_id=7).splitlines()[-1].split()
    assert line[:4] == ["7", model, str(CAMERAS[name].width), str(CAMERAS[name].height)]
    cam = CAMERAS[name]
    n_focal = COLMAP_MODELS[model][1]
    assert float(line[4 + n_focal]) == cam.cx + 0.5 and float(line[5 + n_focal]) == cam.cy + 0.5


def test_writers_refuse_an_unknown_image_size():
    cam = Camera(K(500.0, 500.0, 319.5, 239.5), np.zeros(5), 0, 0)
    for writer in (to_kalibr, to_colmap, to_ros, to_opencv_yaml):
        with pytest.raises(CameraError, match="image size"):
            writer(cam)


def test_opencv_yaml_writer_is_read_by_cv2_filestorage(tmp_path):
    """The file to_opencv_yaml writes is what OpenCV itself reads (and writes)."""
    cam = CAMERAS["rational8"]
    path = write(tmp_path, "calibration.yaml", to_opencv_yaml(cam))
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert np.array_equal(fs.getNode("camera_matrix").mat(), cam.K)
        assert np.array_equal(fs.getNode("distortion_coefficients").mat().ravel(), cam.dist)
        assert (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real())) == (640, 480)
    finally:
        fs.release()


def test_small_numbers_survive_yaml_1_1():
    """PyYAML (YAML 1.1) reads ``1e-05`` as text; the writers put a dot in (``1.0e-05``) and
    the readers take numeric text as a number anyway."""
    cam = Camera(K(500.0, 500.0, 319.5, 239.5), [1e-05, -2e-07, 3e-06, 0.0], 640, 480)
    assert "1.0e-05" in to_kalibr(cam) and "1e-05" not in to_kalibr(cam)
    text = to_kalibr(cam).replace("1.0e-05", "1e-05")
    same_camera(read_kalibr(text), cam)


# ---------------------------------------------------------------- literal files: Kalibr

# The example of Kalibr's wiki ("yaml formats"), with cam_overlaps as kalibr_calibrate_cameras adds it.
KALIBR_DOCS = """\
cam0:
  camera_model: pinhole
  intrinsics: [461.629, 460.152, 362.680, 246.049]
  distortion_model: radtan
  distortion_coeffs: [-0.27695497, 0.06712482, 0.00087538, 0.00011556]
  T_cam_imu:
  - [0.01779318, 0.99967549,-0.01822936, 0.07008565]
  - [-0.9998017, 0.01795239, 0.00860714,-0.01771023]
  - [0.00893160, 0.01807260, 0.99979678, 0.00399246]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: -8.121e-05
  rostopic: /cam0/image_raw
  resolution: [752, 480]
  cam_overlaps: [1]
cam1:
  camera_model: omni
  intrinsics: [0.80065662, 833.006, 830.345, 373.850, 253.749]
  distortion_model: radtan
  distortion_coeffs: [-0.33518750, 0.13211436, 0.00055967, 0.00057686]
  T_cn_cnm1:
  - [ 0.99998854, 0.00216014, 0.00427195,-0.11003785]
  - [-0.00221074, 0.99992702, 0.01187697, 0.00045792]
  - [-0.00424598,-0.01188627, 0.99992034,-0.00064487]
  - [0.0, 0.0, 0.0, 1.0]
  T_cam_imu:
  - [ 0.01567142, 0.99978002,-0.01393948,-0.03997419]
  - [-0.99966203, 0.01595569, 0.02052137,-0.01735854]
  - [ 0.02073927, 0.01361317, 0.99969223, 0.00326019]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: -8.681e-05
  rostopic: /cam1/image_raw
  resolution: [752, 480]
  cam_overlaps: [0]
"""

# A stereo pinhole-equi camchain-imucam as Kalibr writes it (yaml.dump: sorted keys, full digits).
KALIBR_WRITTEN = """\
cam0:
  T_cam_imu:
  - [0.014865542981794, 0.9998809296985291, -0.00041402967673751, -0.02164014549750752]
  - [-0.9995572490082937, 0.01496721332471779, 0.02571552994792917, -0.06467698676805351]
  - [0.02577443669744414, 0.0037561883579702, 0.9996607271779023, 0.009810730589490525]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [1]
  camera_model: pinhole
  distortion_coeffs: [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182]
  distortion_model: equidistant
  intrinsics: [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
  resolution: [512, 512]
  rostopic: /cam0/image_raw
  timeshift_cam_imu: 0.0
cam1:
  T_cam_imu:
  - [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556]
  - [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024]
  - [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038]
  - [0.0, 0.0, 0.0, 1.0]
  T_cn_cnm1:
  - [0.9999994317488622, -0.0008361847221513937, -0.0006612844045898121, -0.10092123225528335]
  - [0.0008042457277382264, 0.9988989443471681, -0.04690684567228134, -0.001964540595211977]
  - [0.0006997790813734836, 0.04690628718225568, 0.9988994544573122, -0.0014652411474862694]
  - [0.0, 0.0, 0.0, 1.0]
  cam_overlaps: [0]
  camera_model: pinhole
  distortion_coeffs: [0.0034003170790442797, 0.001766278153469831, -0.00266312569781606, 0.0003299517423931039]
  distortion_model: equidistant
  intrinsics: [190.44236969414825, 190.4344384721956, 252.59949716835982, 254.91723064636983]
  resolution: [512, 512]
  rostopic: /cam1/image_raw
  timeshift_cam_imu: 0.0
"""


def test_kalibr_docs_example(tmp_path):
    path = write(tmp_path, "camchain-imucam-homeyaml.yaml", KALIBR_DOCS)
    with pytest.raises(CameraError, match=r"holds 2 cameras \(cam0, cam1\)"):
        load_camera(path)
    cam = load_camera(f"{path}#cam0")
    np.testing.assert_array_equal(cam.K, K(461.629, 460.152, 362.680, 246.049))  # Kalibr = OpenCV pixels: no shift
    np.testing.assert_array_equal(cam.dist, [-0.27695497, 0.06712482, 0.00087538, 0.00011556])
    assert (cam.model, cam.width, cam.height, cam.fps) == ("pinhole", 752, 480, None)
    with pytest.raises(CameraError, match=rf"^{re.escape(str(path))}: cam1: Kalibr camera_model 'omni' is not "
                                          r"supported \(only pinhole"):
        load_camera(f"{path}#cam1")


def test_kalibr_written_stereo_equidistant(tmp_path):
    path = write(tmp_path, "camchain.yaml", KALIBR_WRITTEN)
    cam = load_camera(f"{path}#cam1")
    np.testing.assert_array_equal(cam.K, K(190.44236969414825, 190.4344384721956, 252.59949716835982,
                                           254.91723064636983))
    np.testing.assert_array_equal(cam.dist, [0.0034003170790442797, 0.001766278153469831, -0.00266312569781606,
                                             0.0003299517423931039])
    assert (cam.model, cam.width, cam.height) == ("fisheye", 512, 512)


def test_kalibr_single_camera_file(tmp_path):
    """One camera's fields at the top level (Kalibr's CameraParameters), and a chain of one."""
    single = "camera_model: pinhole\nintrinsics: [458.654, 457.296, 367.215, 248.375]\ndistortion_model: none\n" \
             "distortion_coeffs: []\nresolution: [752, 480]\nrostopic: /cam0/image_raw\n"
    cam = load_camera(write(tmp_path, "camera.yaml", single))
    np.testing.assert_array_equal(cam.K, K(458.654, 457.296, 367.215, 248.375))
    assert not cam.has_distortion and cam.model == "pinhole"
    chain = load_camera(write(tmp_path, "one-camchain.yaml", "cam0:\n" + textwrap.indent(single, "  ")))
    np.testing.assert_array_equal(chain.K, cam.K)


# ---------------------------------------------------------------- literal files: COLMAP

COLMAP_DOCS = """\
# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 3
1 SIMPLE_PINHOLE 3072 2304 2559.81 1536 1152
2 PINHOLE 3072 2304 2560.56 2560.56 1536 1152
3 SIMPLE_RADIAL 3072 2304 2559.69 1536 1152 -0.0218531
"""

# As COLMAP's WriteCamerasText writes (precision 17).
COLMAP_WRITTEN = """\
# Camera list with one line of data per camera:
#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]
# Number of cameras: 2
1 OPENCV 752 480 458.65399999999999 457.29599999999999 367.71499999999997 248.875 -0.28340811000000002 0.073959069999999999 0.00019359000000000001 1.76187114e-05
2 OPENCV_FISHEYE 1280 1024 380.81048583984375 380.81048583984375 640.5 512.5 0.016 -0.0028 0.00062 -0.000101
"""


def test_colmap_docs_example_and_half_pixel_shift(tmp_path):
    path = write(tmp_path, "cameras.txt", COLMAP_DOCS)
    with pytest.raises(CameraError, match=r"holds 3 cameras \(1, 2, 3\); choose one with .*cameras.txt#1"):
        load_camera(path)
    one = load_camera(f"{path}#1")
    np.testing.assert_array_equal(one.K, K(2559.81, 2559.81, 1535.5, 1151.5))  # COLMAP (1536, 1152) - 0.5
    assert (one.width, one.height, one.model) == (3072, 2304, "pinhole") and not one.has_distortion
    two = load_camera(f"{path}#2")
    np.testing.assert_array_equal(two.K, K(2560.56, 2560.56, 1535.5, 1151.5))
    three = load_camera(f"{path}#3")
    np.testing.assert_array_equal(three.K, K(2559.69, 2559.69, 1535.5, 1151.5))
    np.testing.assert_array_equal(three.dist, [-0.0218531, 0, 0, 0, 0])
    assert three.source == f"{path}#3"


def test_colmap_written_by_colmap(tmp_path):
    path = write(tmp_path, "cameras.txt", COLMAP_WRITTEN)
    cam = load_camera(f"{path}#1")
    np.testing.assert_allclose(cam.K, K(458.654, 457.296, 367.215, 248.375), rtol=0, atol=1e-12)
    np.testing.assert_allclose(cam.dist, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05, 0], rtol=0,
                               atol=1e-15)
    fish = load_camera(f"{path}#2")
    np.testing.assert_array_equal(fish.K, K(380.81048583984375, 380.81048583984375, 640.0, 512.0))
    np.testing.assert_array_equal(fish.dist, [0.016, -0.0028, 0.00062, -0.000101])
    assert fish.model == "fisheye"


def test_colmap_is_told_by_content_under_another_name(tmp_path):
    cam = load_camera(f"{write(tmp_path, 'intrinsics.txt', COLMAP_DOCS)}#2")
    assert cam.cx == 1535.5
    assert detect_format("2 PINHOLE 640 480 500 500 320 240\n") == "colmap"


# ---------------------------------------------------------------- literal files: ROS

# camera_calibration's ost.yaml (Calibrator.lryaml: numpy array2string, 5 and 8 digits).
ROS_OST = """\
image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [485.43242,   0.     , 326.41235,
           0.     , 486.18976, 242.73012,
           0.     ,   0.     ,   1.     ]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.334912, 0.117409, 0.000934, -0.001105, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1., 0., 0.,
         0., 1., 0.,
         0., 0., 1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [409.61252,   0.     , 325.11329,   0.     ,
           0.     , 440.28619, 241.39287,   0.     ,
           0.     ,   0.     ,   1.     ,   0.     ]
"""

# camera_calibration_parsers' writeCalibrationYml (yaml-cpp: integral doubles as 0 and 1).
ROS_PARSERS = """\
image_width: 1280
image_height: 720
camera_name: fisheye_front
camera_matrix:
  rows: 3
  cols: 3
  data: [380.25, 0, 640.5, 0, 380.125, 360.75, 0, 0, 1]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [0.016, -0.0028, 0.00062, -0.000101]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [380.25, 0, 640.5, 0, 0, 380.125, 360.75, 0, 0, 0, 1, 0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: false
"""

# `ros2 topic echo /camera/camera_info` (two messages; ROS 2 fields are lower case).
ROS2_ECHO = """\
header:
  stamp:
    sec: 1712345678
    nanosec: 123456789
  frame_id: camera_color_optical_frame
height: 480
width: 640
distortion_model: rational_polynomial
d:
- 0.4123
- -0.0871
- 0.00093410238
- -0.00110523184
- 0.0021
- 0.7345
- -0.0412
- 0.0113
k:
- 605.9783325195312
- 0.0
- 323.4398193359375
- 0.0
- 605.8385620117188
- 247.8668212890625
- 0.0
- 0.0
- 1.0
r:
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
- 0.0
- 0.0
- 1.0
p:
- 605.9783325195312
- 0.0
- 323.4398193359375
- 0.0
- 0.0
- 605.8385620117188
- 247.8668212890625
- 0.0
- 0.0
- 0.0
- 1.0
- 0.0
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: false
---
header:
  stamp:
    sec: 1712345678
    nanosec: 156789012
  frame_id: camera_color_optical_frame
height: 480
width: 640
distortion_model: rational_polynomial
d: [0.4123, -0.0871, 0.00093410238, -0.00110523184, 0.0021, 0.7345, -0.0412, 0.0113]
k: [605.9783325195312, 0.0, 323.4398193359375, 0.0, 605.8385620117188, 247.8668212890625, 0.0, 0.0, 1.0]
r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
p: [605.9783325195312, 0.0, 323.4398193359375, 0.0, 0.0, 605.8385620117188, 247.8668212890625, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi:
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: false
---
"""

# `rostopic echo -n 1 /camera/camera_info` (ROS 1: upper-case D, K, R, P).
ROS1_ECHO = """\
header: 
  seq: 1523
  stamp: 
    secs: 1519315393
    nsecs: 812362000
  frame_id: "camera_color_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [0.0, 0.0, 0.0, 0.0, 0.0]
K: [615.1342163085938, 0.0, 323.4524841308594, 0.0, 615.3281860351562, 240.1193084716797, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [615.1342163085938, 0.0, 323.4524841308594, 0.0, 0.0, 615.3281860351562, 240.1193084716797, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: 
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
"""


def test_ros_camera_calibration_ost_yaml(tmp_path):
    """ROS = OpenCV pixels (camera_calibration runs cv2.calibrateCamera): K as written;
    R and P (the rectified image) are not used."""
    cam = load_camera(write(tmp_path, "ost.yaml", ROS_OST))
    np.testing.assert_array_equal(cam.K, K(485.43242, 486.18976, 326.41235, 242.73012))
    np.testing.assert_array_equal(cam.dist, [-0.334912, 0.117409, 0.000934, -0.001105, 0.0])
    assert (cam.model, cam.width, cam.height) == ("pinhole", 640, 480)
    assert load_camera(f"{tmp_path / 'ost.yaml'}#narrow_stereo").cx == 326.41235  # its camera_name


def test_ros_camera_calibration_parsers_file(tmp_path):
    cam = load_camera(write(tmp_path, "fisheye_front.yaml", ROS_PARSERS))
    np.testing.assert_array_equal(cam.K, K(380.25, 380.125, 640.5, 360.75))
    np.testing.assert_array_equal(cam.dist, [0.016, -0.0028, 0.00062, -0.000101])
    assert (cam.model, cam.width, cam.height) == ("fisheye", 1280, 720)


def test_ros2_topic_echo_dump(tmp_path):
    cam = load_camera(write(tmp_path, "camera_info.yaml", ROS2_ECHO))
    np.testing.assert_array_equal(cam.K, K(605.9783325195312, 605.8385620117188, 323.4398193359375,
                                           247.8668212890625))
    np.testing.assert_array_equal(cam.dist, [0.4123, -0.0871, 0.00093410238, -0.00110523184, 0.0021, 0.7345,
                                             -0.0412, 0.0113])
    assert (cam.model, cam.width, cam.height) == ("pinhole", 640, 480)


def test_ros1_rostopic_echo_dump(tmp_path):
    cam = load_camera(write(tmp_path, "camera_info.txt", ROS1_ECHO))
    np.testing.assert_array_equal(cam.K, K(615.1342163085938, 615.3281860351562, 323.4524841308594,
                                           240.1193084716797))
    assert not cam.has_distortion and (cam.width, cam.height) == (640, 480)


def test_opencv_filestorage_and_ros_are_told_apart(tmp_path):
    """Both have camera_matrix: OpenCV's has %YAML:1.0 and !!opencv-matrix (read by the
    FileStorage reader), ROS's neither (read with PyYAML)."""
    opencv = to_opencv_yaml(CAMERAS["radtan5"])
    assert detect_format(opencv) == "opencv" and detect_format(ROS_OST) == "yaml"
    same_camera(load_camera(write(tmp_path, "a.yaml", opencv)), CAMERAS["radtan5"])
    headless = opencv.replace("%YAML:1.0\n---\n", "")  # the !!opencv-matrix tags still say OpenCV
    same_camera(load_camera(write(tmp_path, "b.yaml", headless)), CAMERAS["radtan5"])


# ---------------------------------------------------------------- the distortion formulas


def colmap_img_from_cam(model: str, params, u, v):
    """COLMAP's ImgFromCam (src/colmap/sensor/models.h), w = 1, transcribed line by line."""
    p = list(params)
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                 "SIMPLE_FISHEYE"):
        f1 = f2 = p[0]
        c1, c2, extra = p[1], p[2], p[3:]
    else:
        f1, f2, c1, c2, extra = p[0], p[1], p[2], p[3], p[4:]
    if model in ("OPENCV_FISHEYE", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "SIMPLE_FISHEYE", "FISHEYE"):
        r = np.sqrt(u * u + v * v)  # FisheyeFromNormal
        scale = np.where(r > np.finfo(float).eps, np.arctan(r) / np.where(r > 0, r, 1), 1.0)
        uu, vv = u * scale, v * scale
        k = list(extra) + [0.0] * (4 - len(extra))
        theta2 = uu * uu + vv * vv
        radial = k[0] * theta2 + k[1] * theta2**2 + k[2] * theta2**3 + k[3] * theta2**4
        return np.column_stack([f1 * (uu + uu * radial) + c1, f2 * (vv + vv * radial) + c2])
    u2, uv, v2 = u * u, u * v, v * v
    r2 = u2 + v2
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        du = dv = 0.0
    elif model == "SIMPLE_RADIAL":
        du, dv = u * extra[0] * r2, v * extra[0] * r2
    elif model == "RADIAL":
        radial = extra[0] * r2 + extra[1] * r2 * r2
        du, dv = u * radial, v * radial
    elif model == "OPENCV":
        k1, k2, p1, p2 = extra
        radial = k1 * r2 + k2 * r2 * r2
        du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u2)
        dv = v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v2)
    elif model == "FULL_OPENCV":
        k1, k2, p1, p2, k3, k4, k5, k6 = extra
        r4, r6 = r2 * r2, r2 * r2 * r2
        radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
        du = u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u2) - u
        dv = v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v2) - v
    return np.column_stack([f1 * (u + du) + c1, f2 * (v + dv) + c2])


COLMAP_PARAMS = {
    "SIMPLE_PINHOLE": [612.25, 320.5, 240.5],
    "PINHOLE": [612.25, 611.75, 320.5, 240.5],
    "SIMPLE_RADIAL": [612.25, 320.5, 240.5, -0.11],
    "RADIAL": [612.25, 320.5, 240.5, -0.11, 0.023],
    "OPENCV": [612.25, 611.75, 320.5, 240.5, -0.27, 0.067, 0.0012, -0.0007],
    "FULL_OPENCV": [612.25, 611.75, 320.5, 240.5, 0.41, -0.087, 0.0012, -0.0007, 0.0021, 0.73, -0.041, 0.011],
    "OPENCV_FISHEYE": [380.25, 380.125, 640.5, 512.5, 0.016, -0.0028, 0.00062, -0.000101],
    "SIMPLE_RADIAL_FISHEYE": [380.25, 640.5, 512.5, 0.016],
    "RADIAL_FISHEYE": [380.25, 640.5, 512.5, 0.016, -0.0028],
    "SIMPLE_FISHEYE": [380.25, 640.5, 512.5],
    "FISHEYE": [380.25, 380.125, 640.5, 512.5],
}


@pytest.mark.parametrize("model", COLMAP_MODELS)
def test_colmap_formulas_equal_opencv(model):
    """COLMAP's own projection (transcribed) = Camera.pixels + 0.5 px for every model read,
    on rays up to about 40 degrees off the axis (the centre included)."""
    assert set(COLMAP_PARAMS) == set(COLMAP_MODELS)
    w, h = (1280, 1024) if "FISHEYE" in model else (640, 480)
    cam = read_colmap(f"1 {model} {w} {h} " + " ".join(map(repr, COLMAP_PARAMS[model])))
    u, v = (g.ravel() for g in np.meshgrid(np.linspace(-0.8, 0.8, 9), np.linspace(-0.6, 0.6, 7)))
    colmap = colmap_img_from_cam(model, COLMAP_PARAMS[model], u, v)
    np.testing.assert_allclose(cam.pixels(np.column_stack([u, v])) + 0.5, colmap, rtol=0, atol=1e-9)
    # and back (cv2.undistortPoints iterates 20 times: 1e-6 in the corners of the strong rational model)
    np.testing.assert_allclose(cam.normalize(colmap - 0.5), np.column_stack([u, v]), rtol=0, atol=1e-6)


def test_colmap_refused_models_are_not_silently_read():
    for model, n in (("FOV", 5), ("THIN_PRISM_FISHEYE", 16), ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
                     ("SIMPLE_DIVISION", 4), ("DIVISION", 5), ("EUCM", 6), ("EQUIRECTANGULAR", 2)):
        with pytest.raises(CameraError, match=rf"COLMAP model '{model}' is not supported"):
            read_colmap(f"1 {model} 640 480 " + " ".join(["0.5"] * n))


def kalibr_project(intrinsics, distortion: str, coeffs, u, v):
    """aslam_cv's PinholeProjection::euclideanToKeypoint with RadialTangentialDistortion /
    EquidistantDistortion::distort (kalibr: aslam_cv/aslam_cameras/include/aslam/cameras/
    implementation/), transcribed."""
    fu, fv, cu, cv_ = intrinsics
    if distortion == "radtan":
        k1, k2, p1, p2 = coeffs
        mx2, my2, mxy = u * u, v * v, u * v
        rho2 = mx2 + my2
        rad = k1 * rho2 + k2 * rho2 * rho2
        x = u + u * rad + 2.0 * p1 * mxy + p2 * (rho2 + 2.0 * mx2)
        y = v + v * rad + 2.0 * p2 * mxy + p1 * (rho2 + 2.0 * my2)
    else:
        k1, k2, k3, k4 = coeffs
        r = np.sqrt(u * u + v * v)
        theta = np.arctan(r)
        t2 = theta * theta
        thetad = theta * (1 + k1 * t2 + k2 * t2**2 + k3 * t2**3 + k4 * t2**4)
        scaling = np.where(r > 1e-8, thetad / np.where(r > 0, r, 1), 1.0)
        x, y = u * scaling, v * scaling
    return np.column_stack([fu * x + cu, fv * y + cv_])


@pytest.mark.parametrize("distortion, coeffs", [("radtan", [-0.27695497, 0.06712482, 0.00087538, 0.00011556]),
                                                ("equidistant", [0.0034823894, 0.0007150348, -0.0020532361,
                                                                 0.0002029367])])
def test_kalibr_formulas_equal_opencv(distortion, coeffs):
    """Kalibr's radtan = OpenCV k1 k2 p1 p2 and equidistant = cv2.fisheye, with the same
    pixel origin (Kalibr starts the principal point at (cols - 1) / 2)."""
    intrinsics = [461.629, 460.152, 362.680, 246.049]
    cam = read_kalibr(f"cam0: {{camera_model: pinhole, intrinsics: {intrinsics}, distortion_model: {distortion}, "
                      f"distortion_coeffs: {coeffs}, resolution: [752, 480]}}")
    u, v = (g.ravel() for g in np.meshgrid(np.linspace(-1.0, 1.0, 9), np.linspace(-0.7, 0.7, 7)))
    np.testing.assert_allclose(cam.pixels(np.column_stack([u, v])), kalibr_project(intrinsics, distortion, coeffs,
                                                                                    u, v), rtol=0, atol=1e-9)


def test_ros_equidistant_is_cv2_fisheye():
    """camera_calibration calibrates ``equidistant`` with cv2.fisheye.calibrate: the same
    coefficients, and the same projection as Kalibr's equidistant."""
    cam = read_ros(ROS_PARSERS)
    uv = np.column_stack([np.linspace(-1.2, 1.2, 25), np.linspace(0.9, -0.9, 25)])
    direct = cv2.fisheye.distortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist)[:, 0, :]
    np.testing.assert_allclose(cam.pixels(uv), direct, rtol=0, atol=1e-9)
    intrinsics = [cam.fx, cam.fy, cam.cx, cam.cy]
    np.testing.assert_allclose(cam.pixels(uv), kalibr_project(intrinsics, "equidistant", cam.dist, *uv.T), rtol=0,
                               atol=1e-9)


# ---------------------------------------------------------------- refusals

KALIBR_CAM = {"camera_model": "pinhole", "intrinsics": "[461.6, 460.1, 362.6, 246.0]", "distortion_model": "radtan",
              "distortion_coeffs": "[-0.27, 0.067, 0.0008, 0.0001]", "resolution": "[752, 480]"}


def kalibr(**changes):
    fields = {**KALIBR_CAM, **changes}
    return "cam0:\n" + "".join(f"  {k}: {v}\n" for k, v in fields.items() if v is not None)


ROS_MSG = "height: 480\nwidth: 640\ndistortion_model: plumb_bob\nd: [0.1, -0.2, 0.0, 0.0, 0.0]\n" \
          "k: [500.0, 0.0, 319.5, 0.0, 500.0, 239.5, 0.0, 0.0, 1.0]\n"

REFUSALS = [
    # Kalibr
    ("camchain.yaml", kalibr(camera_model="ds", intrinsics="[-0.2, 0.59, 317.5, 316.1, 724.8, 546.5]"),
     r"cam0: Kalibr camera_model 'ds' is not supported"),
    ("camchain.yaml", kalibr(camera_model="eucm"), r"cam0: Kalibr camera_model 'eucm' is not supported"),
    ("camchain.yaml", kalibr(distortion_model="fov", distortion_coeffs="[0.9]"),
     r"cam0: Kalibr distortion_model 'fov' is not supported"),
    ("camchain.yaml", kalibr(distortion_coeffs="[-0.27, 0.067, 0.0008, 0.0001, 0.01]"),
     r"'distortion_coeffs' must have 4 numbers, got 5"),
    ("camchain.yaml", kalibr(distortion_model="none", distortion_coeffs="[0.1]"),
     r"distortion_model none has no distortion_coeffs, got a list of 1 item"),
    ("camchain.yaml", kalibr(intrinsics="[461.6, 460.1, 362.6]"), r"'intrinsics' must have 4 numbers, got 3"),
    ("camchain.yaml", kalibr(intrinsics=None), r"cam0: 'intrinsics' is required"),
    ("camchain.yaml", kalibr(distortion_model=None), r"cam0: 'distortion_model' is required"),
    ("camchain.yaml", kalibr(resolution=None), r"cam0: 'resolution' is required"),
    ("camchain.yaml", kalibr(resolution="[752.5, 480]"), r"'resolution\[0\]' must be a whole number"),
    ("camchain.yaml", kalibr(resolution="752"), r"'resolution' must be \[width, height\]"),
    ("camchain.yaml", kalibr(intrinsics="[fu, fv, pu, pv]"), r"'intrinsics\[0\]' must be a number, got 'fu'"),
    ("camchain.yaml", kalibr(intrinsics="[.nan, 460.1, 362.6, 246.0]"), r"'intrinsics\[0\]' must be a finite"),
    ("camchain.yaml", kalibr(camera_model="[pinhole]"), r"'camera_model' must be a name, got a list"),
    ("camchain.yaml", kalibr() + "cam1: 5\n", r"holds 2 cameras \(cam0, cam1\)"),
    ("camchain.yaml", "cam0: {camera_model: pinhole, intrinsics: [1, 2, 3, 4]\n", r"not valid YAML"),
    ("camchain.yaml", "cam0:\n  camera_model: pinhole\n   intrinsics: [1, 2]\n", r"not valid YAML .*line"),
    ("camchain.yaml", "cam0:\n  camera_model: pinhole\n\tintrinsics: [1, 2]\n", r"not valid YAML"),
    ("camchain.yaml", "[" * 5000 + "]" * 5000, r"nested too deeply|not valid YAML"),
    ("camchain.yaml", kalibr(intrinsics="&a [*a, 1, 2, 3]"), r"'intrinsics\[0\]' must be a number, got a list"),
    ("camchain.yaml", "cam0: {camera_model: pinhole, time: 2024-02-30}\n", r"YAML value that cannot be read"),
    ("camchain.yaml", "- 1\n- 2\n", r"expected a YAML mapping of camera fields, got a list"),
    ("camchain.yaml", "just text\n", r"expected a YAML mapping"),
    ("camchain.yaml", "foo: 1\nbar: [1, 2]\n", r"YAML without the fields of a Kalibr camchain .* or a ROS camera_info"),
    ("camchain.yaml", "", r"empty YAML file"),
    # COLMAP
    ("cameras.txt", "1 FOV 640 480 500 500 320 240 0.9\n", r"line 1: camera 1: COLMAP model 'FOV' is not supported"),
    ("cameras.txt", "1 OPENCV 640 480 500 500 320 240 0.1 0.01\n", r"camera 1: OPENCV has 8 parameters, got 6"),
    ("cameras.txt", "1 PINHOLE 640.5 480 500 500 320 240\n", r"line 1: WIDTH must be a whole number"),
    ("cameras.txt", "1 PINHOLE 640 480 500 nan 320 240\n", r"line 1: PARAMS\[1\] must be a finite number, got 'nan'"),
    ("cameras.txt", "1 PINHOLE 640 480 500 1e999 320 240\n", r"PARAMS\[1\] must be a finite number"),
    ("cameras.txt", "x PINHOLE 640 480 500 500 320 240\n", r"CAMERA_ID must be a whole number"),
    ("cameras.txt", "1 PINHOLE 640\n", r"line 1: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'"),
    ("cameras.txt", "1 PINHOLE 640 480 500 500 320 240\n1 PINHOLE 640 480 500 500 320 240\n",
     r"line 2: camera 1 is listed twice"),
    ("cameras.txt", "# Camera list with one line of data per camera:\n# Number of cameras: 0\n", r"holds no camera"),
    ("cameras.txt", "1 PINHOLE 640 480 -500 500 320 240\n", r"positive fx, fy"),
    # ROS
    ("ost.yaml", ROS_OST.replace("plumb_bob", "kannala_brandt"),
     r"ROS distortion_model 'kannala_brandt' is not supported"),
    ("ost.yaml", ROS_OST.replace("cols: 5", "cols: 6"), r"'distortion_coefficients.data' must have 6 numbers, got 5"),
    ("ost.yaml", ROS_OST.replace("distortion_model: plumb_bob", "distortion_model: rational_polynomial"),
     r"distortion_model rational_polynomial has 8, 12 or 14 coefficients, got 5"),
    ("ost.yaml", ROS_OST.replace("image_width: 640\n", ""), r"'image_width' is required"),
    ("ost.yaml", ROS_OST.replace("  rows: 3\n  cols: 3\n  data: [485", "  rows: 2\n  cols: 3\n  data: [485", 1),
     r"'camera_matrix' must be 3x3, got 2x3"),
    ("ost.yaml", ROS_OST.replace("camera_matrix:\n  rows: 3\n  cols: 3\n", "camera_matrix:\n"),
     r"camera_matrix: 'rows' is required"),
    ("ost.yaml", ROS_OST.replace("camera_matrix:\n", "camera_matrix: [1, 2]\nx:\n"),
     r"'camera_matrix' must be a mapping with rows, cols and data"),
    ("fisheye_front.yaml", ROS_PARSERS.replace("binning_x: 0", "binning_x: 2"), r"'binning_x' is 2"),
    ("fisheye_front.yaml", ROS_PARSERS.replace("x_offset: 0", "x_offset: 16"), r"'roi' .* is a window of the"),
    ("camera_info.yaml", ROS_MSG.replace("k: [500.0", "k: [0.0").replace("500.0, 239.5", "0.0, 0.0")
     .replace("319.5", "0.0").replace("1.0]", "0.0]"), r"all zero \(an uncalibrated camera"),
    ("camera_info.yaml", ROS_MSG.replace("k: [500.0, 0.0,", "k: [500.0,"), r"'k' must have 9 numbers, got 8"),
    ("camera_info.yaml", ROS_MSG.replace("width: 640", "width: 0"), r"'width' must be a whole number in \[1,"),
    ("camera_info.yaml", ROS_MSG.replace("distortion_model: plumb_bob\n", ""), r"'distortion_model' is required"),
    ("camera_info.yaml", ROS_MSG.replace("d: [0.1, -0.2, 0.0, 0.0, 0.0]", "d: [0.1, -0.2, 0.0]"),
     r"plumb_bob has 4 or 5 coefficients, got 3"),
    ("camera_info.yaml", ROS_MSG.replace("k: [", "k: '<array type: double[9]>' #"),
     r"'k' must be a list of numbers, got '<array type"),
]


@pytest.mark.parametrize("name, text, message", REFUSALS,
                         ids=[f"{i}-{r[0]}" for i, r in enumerate(REFUSALS)])
def test_refusals_name_the_problem(tmp_path, name, text, message):
    path = write(tmp_path, name, text)
    with pytest.raises(CameraError) as err:
        load_camera(path)
    assert re.search(message, str(err.value)), str(err.value)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def test_selection_rules(tmp_path):
    """``#name`` only when the path as given does not exist; unknown names list the real ones;
    single-camera formats hold nothing to select."""
    chain = write(tmp_path, "camchain.yaml", KALIBR_DOCS)
    with pytest.raises(CameraError, match=r"no camera 'cam7' in the file \(it holds cam0, cam1\)"):
        load_camera(f"{chain}#cam7")
    colmap = write(tmp_path, "cameras.txt", COLMAP_DOCS)
    with pytest.raises(CameraError, match=r"no camera '9' in the file \(it holds 1, 2, 3\)"):
        load_camera(f"{colmap}#9")
    assert load_camera(f"{colmap}#02").fx == 2560.56  # an id is a number
    json_path = write(tmp_path, "camera.json", to_json(CAMERAS["radtan4"]))
    with pytest.raises(CameraError, match=r"a JSON camera file holds one camera, so '#cam0' selects nothing"):
        load_camera(f"{json_path}#cam0")
    with pytest.raises(CameraError, match=r"no camera 'left' in the file \(it holds narrow_stereo\)"):
        load_camera(f"{write(tmp_path, 'ost.yaml', ROS_OST)}#left")
    with pytest.raises(CameraError, match=r"camera file not found: .*missing.yaml#cam0"):
        load_camera(tmp_path / "missing.yaml#cam0")
    with pytest.raises(CameraError, match=r"is not a regular file"):
        load_camera(f"{tmp_path}#cam0")  # the part before '#' must be a file too
    hashed = write(tmp_path, "rig#2.json", to_json(CAMERAS["fisheye"]))  # an existing path is taken whole
    same_camera(load_camera(hashed), CAMERAS["fisheye"])
    many = write(tmp_path, "many.txt", "".join(f"{i} PINHOLE 640 480 500 500 320 240\n" for i in range(1, 21)))
    with pytest.raises(CameraError, match=r"holds 20 cameras \(1, 2, 3, 4, 5, 6, 7, 8 and 12 more\)"):
        load_camera(many)
