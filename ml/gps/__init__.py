"""GPS tracks: sniff, parse and normalize the GPS a phone or camera recorded during a drive.

Every accepted format is turned into one :class:`ml.track.Track` (UTC Unix seconds, WGS84
degrees, SI units, NaN where the source has no value), and every client-caused problem into a
:class:`GpsError` that says where the file is wrong and how to fix it. Points are kept in file
order; exact consecutive repeats (same time and position) are dropped, and any other
non-increasing time is an error naming the point.

The package has the mapillary_tools shape: ``base`` (the reader protocol, the error, sniffing
and the checks every format shares), ``factory`` (:func:`parse_gps`, :func:`sniff_gps_format`)
and one module per format (``source_format``), each documenting what it reads:

- ``gpx``: GPX 1.0 / 1.1 (``gpx``);
- ``nmea``: NMEA 0183 RMC/GGA (``nmea``);
- ``csv``: GPSLogger for Android CSV (``gpslogger_csv``) and generic CSV (``csv``);
- ``geojson``: timed GeoJSON Points or lines with coordTimes (``geojson``);
- ``exif``: geotagged JPEG photos (``exif_jpeg``; :func:`track_from_photos`);
- ``gpmf``: GoPro MP4 telemetry (``gpmf``; :func:`track_from_mp4`, read from the video).
"""

from ml.gps.base import HDOP_TO_ACCURACY_M, KNOTS_TO_MPS, SNIFF_BYTES, GpsError
from ml.gps.exif import track_from_photos
from ml.gps.factory import UPLOAD_FORMATS, parse_gps, sniff_gps_format
from ml.gps.gpmf import track_from_mp4

__all__ = [
    "HDOP_TO_ACCURACY_M",
    "KNOTS_TO_MPS",
    "SNIFF_BYTES",
    "UPLOAD_FORMATS",
    "GpsError",
    "parse_gps",
    "sniff_gps_format",
    "track_from_mp4",
    "track_from_photos",
]
