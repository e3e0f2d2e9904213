"""ponymitsuba.train"""
