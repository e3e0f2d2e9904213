"""ponymitsuba.integrators"""
