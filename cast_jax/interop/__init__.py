"""cast_jax datasets in other robot-learning tools' formats: Open X-Embodiment RLDS (`rlds_export`) and LeRobot
(`lerobot_export`), both fed episode by episode from one reading of the CAST schema (`episodes`)."""
