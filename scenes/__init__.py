"""ponymitsuba.scenes"""
