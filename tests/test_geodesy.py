import numpy as np

from farsight_data.geo.geodesy import GeoPoint, enu_to_geodetic, geodesic_distance_m, geodetic_to_enu


def test_enu_round_trip_and_axes():
    origin = GeoPoint(41.8781, -87.6298, 150.0)
    enu = np.array([[0.0, 0.0, 0.0], [1000.0, 0.0, 0.0], [0.0, 1000.0, 0.0], [300.0, -200.0, 50.0]])
    geo = enu_to_geodetic(enu, origin)
    back = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], origin)
    assert np.allclose(back, enu, atol=1e-6)
    assert np.allclose(geo[0], [origin.lat, origin.lon, origin.alt])
    assert geo[1, 1] > origin.lon and np.isclose(geo[1, 0], origin.lat, atol=1e-4)  # east: longitude grows
    assert geo[2, 0] > origin.lat  # north: latitude grows


def test_geodesic_distance_matches_enu_for_short_baselines():
    origin = GeoPoint(55.7047, 13.1910, 80.0)
    geo = enu_to_geodetic(np.array([[-400.0, 0.0, 0.0], [400.0, 300.0, 0.0]]), origin)
    d = geodesic_distance_m(GeoPoint(*geo[0]), GeoPoint(*geo[1]))
    assert abs(d - 854.4) < 0.1  # sqrt(800^2 + 300^2) = 854.40 m on the tangent plane
