"""A static TF tree (from ``/tf_static``) and the transform between two of its frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.so3 import quat_to_matrix


@dataclass
class StaticTfTree:
    #: child frame -> (parent frame, 4x4 pose of the child in the parent: p_parent = T p_child)
    edges: dict[str, tuple[str, np.ndarray]]

    @staticmethod
    def from_messages(msgs) -> "StaticTfTree":
        edges = {}
        for msg in msgs:
            for tf in msg.transforms:
                r, t = tf.transform.rotation, tf.transform.translation
                T = np.eye(4)
                T[:3, :3] = quat_to_matrix(np.array([r.w, r.x, r.y, r.z]))
                T[:3, 3] = [t.x, t.y, t.z]
                edges[tf.child_frame_id.lstrip("/")] = (tf.header.frame_id.lstrip("/"), T)
        return StaticTfTree(edges)

    def _to_root(self, frame: str) -> list[tuple[str, np.ndarray]]:
        chain, seen = [], set()
        while frame in self.edges and frame not in seen:
            seen.add(frame)
            parent, T = self.edges[frame]
            chain.append((frame, T))
            frame = parent
        chain.append((frame, np.eye(4)))
        return chain

    def pose_in_root(self, frame: str) -> tuple[str, np.ndarray]:
        T = np.eye(4)
        chain = self._to_root(frame)
        for _, Tc in chain[:-1]:  # child first: p_root = T_root_..._parent T_parent_child p_child
            T = Tc @ T
        return chain[-1][0], T

    def transform(self, target: str, source: str) -> np.ndarray | None:
        """4x4 mapping coordinates in ``source`` to ``target`` (e.g. Kalibr T_cam_imu = transform(cam, imu))."""
        frames = self.frames()
        if target not in frames or source not in frames:
            return None
        root_t, T_root_target = self.pose_in_root(target)
        root_s, T_root_source = self.pose_in_root(source)
        if root_t != root_s:
            return None
        return np.linalg.inv(T_root_target) @ T_root_source

    def frames(self) -> set[str]:
        return set(self.edges) | {p for p, _ in self.edges.values()}

    def leaf_guess(self, word: str) -> str | None:
        hits = sorted(f for f in self.frames() if word in f.lower())
        return hits[0] if hits else None
