"""mapreview.web"""
