"""firmware_host"""
