"""mapreview.logs: read any flight log into a :class:`~mapreview.types.Flight`.

``open_flight(paths, config, progress=False)`` reads ROS1 bags, ROS2 bag folders (sqlite3 or
mcap storage), lone ``.db3`` files, bare ``.mcap`` files and CARMEN logs (:mod:`.carmen`); ``report.format_info`` /
``report.info_dict`` describe the result.
"""

from mapreview.logs.reader import open_flight

__all__ = ["open_flight"]
