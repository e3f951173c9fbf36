"""Writing ROS 1 and ROS 2 bags in tests, with rosbags' own writers (callers skip without it:
``pytest.importorskip("rosbags")`` before importing this module)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

ROS1 = get_typestore(Stores.ROS1_NOETIC)
ROS2 = get_typestore(Stores.LATEST)


class BagWriter:
    """A ROS 1 or ROS 2 bag being written: ``image``, ``compressed`` and ``camera_info``."""

    def __init__(self, path: Path, storage: str = "ros1"):
        self.ros1 = storage == "ros1"
        self.ts = ROS1 if self.ros1 else ROS2
        if self.ros1:
            self.w = Writer1(path)
        else:
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer2(path, version=9, storage_plugin=plugin)
        self.w.open()
        self.conns: dict[str, object] = {}

    def _write(self, topic: str, msgtype: str, stamp: int, **fields) -> None:
        T = self.ts.types
        if topic not in self.conns:
            self.conns[topic] = self.w.add_connection(topic, msgtype, typestore=self.ts)
        time = T["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
        head = {"seq": 0} if self.ros1 else {}
        header = T["std_msgs/msg/Header"](**head, stamp=time, frame_id=topic.split("/")[1])
        msg = T[msgtype](header=header, **fields)
        raw = (
            self.ts.serialize_ros1(msg, msgtype)
            if self.ros1
            else self.ts.serialize_cdr(msg, msgtype)
        )
        self.w.write(self.conns[topic], stamp, raw)

    def image(self, topic: str, stamp: int, img: np.ndarray, encoding: str = "mono8") -> None:
        h, w = img.shape[:2]
        data = np.ascontiguousarray(img).reshape(-1).view(np.uint8)
        self._write(
            topic,
            "sensor_msgs/msg/Image",
            stamp,
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=data.size // h,
            data=data,
        )

    def compressed(self, topic: str, stamp: int, data: bytes, fmt: str = "png") -> None:
        buf = np.frombuffer(data, dtype=np.uint8)
        self._write(topic, "sensor_msgs/msg/CompressedImage", stamp, format=fmt, data=buf)

    def camera_info(self, topic: str, stamp: int, info: dict) -> None:
        T = self.ts.types
        roi = T["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        )
        arrays = {
            k if self.ros1 else k.lower(): np.asarray(info[k], dtype=np.float64) for k in "DKRP"
        }
        self._write(
            topic,
            "sensor_msgs/msg/CameraInfo",
            stamp,
            height=info["height"],
            width=info["width"],
            distortion_model=info["model"],
            binning_x=0,
            binning_y=0,
            roi=roi,
            **arrays,
        )

    def close(self) -> None:
        self.w.close()
